"""Procedural rooms: furniture built from boxes, placed without overlap, with known relations.

A :class:`Room` is a list of :class:`SceneObject` in the room frame (metres, +Z up, floor at z=0,
walls along x=0, x=W, y=0, y=D). :func:`build_mesh` tessellates it into the per-vertex-labelled
triangle mesh every dataset file is written from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from sgprep.datasets.base import PREDICATES
from sgprep.sample.catalog import CLASSES, COLOR_RGB, ROOM_TYPES

WALL_THICKNESS = 0.1
CAMERA_RING = 0.7  # cameras move on a loop this far from the walls
INTERIOR_MARGIN = 1.0  # free-standing furniture keeps this far from the walls
STRUCTURE = ("floor", "wall", "ceiling")


@dataclass
class SceneObject:
    """One object instance. ``parts`` are boxes ``(centre (3,), half size (3,))`` in the object frame,
    whose origin is the centre of the object's base; ``yaw`` and ``position`` place it in the room."""

    id: int
    label: str
    color: str
    state: str
    parts: list[tuple[np.ndarray, np.ndarray]]
    position: np.ndarray
    yaw: float = 0.0
    placement: str = "floor"  # floor | against | wall | on:<parent id> | structure | clutter
    wall: int = -1  # which wall for against/wall placements (0: y=0, 1: x=W, 2: y=D, 3: x=0)
    deform: np.ndarray = field(default_factory=lambda: np.eye(3))  # non-rigid change, object frame

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) object → room transform (rigid part only)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        m = np.eye(4)
        m[:2, :2] = [[c, -s], [s, c]]
        m[:3, 3] = self.position
        return m

    def local_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.min([c - h for c, h in self.parts], axis=0)
        hi = np.max([c + h for c, h in self.parts], axis=0)
        return lo, hi

    def footprint(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (xy) bounds of the object in the room: (lo (2,), hi (2,))."""
        lo, hi = self.local_bounds()
        corners = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        xy = corners @ self.matrix[:3, :3].T + self.position
        return xy[:, :2].min(0), xy[:, :2].max(0)

    @property
    def top(self) -> float:
        return float(self.position[2] + self.local_bounds()[1][2])


@dataclass
class Room:
    """A room: its size (W, D, H) in metres, type and objects (structure first)."""

    size: np.ndarray
    kind: str
    objects: list[SceneObject]

    def by_id(self) -> dict[int, SceneObject]:
        return {o.id: o for o in self.objects}


def _box(centre, size) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(centre, float), np.asarray(size, float) / 2


def shape_parts(label: str, w: float, d: float, h: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes making up an object of class ``label`` with overall size w × d × h (object frame)."""
    leg = 0.04
    legs = [_box((sx * (w / 2 - leg), sy * (d / 2 - leg), (h - 0.04) / 2), (leg, leg, h - 0.04))
            for sx in (-1, 1) for sy in (-1, 1)]
    if label == "chair":
        seat = 0.46
        return [_box((0, 0, seat), (w, d, 0.05)), _box((0, -d / 2 + 0.03, (seat + h) / 2 + 0.02),
                (w, 0.05, h - seat))] + [_box((sx * (w / 2 - leg), sy * (d / 2 - leg), seat / 2), (leg, leg, seat))
                                         for sx in (-1, 1) for sy in (-1, 1)]
    if label in ("table", "desk"):
        return [_box((0, 0, h - 0.02), (w, d, 0.04))] + legs
    if label == "bed":
        return [_box((0, 0, 0.175), (w, d, 0.35)), _box((0, 0.03, 0.43), (w - 0.06, d - 0.08, 0.16)),
                _box((0, -d / 2 + 0.03, 0.5), (w, 0.06, 1.0))]
    if label == "sofa":
        return [_box((0, 0.05, 0.21), (w - 0.3, d - 0.1, 0.42)), _box((0, -d / 2 + 0.1, h / 2), (w, 0.2, h)),
                _box((-w / 2 + 0.075, 0.05, 0.3), (0.15, d - 0.1, 0.6)),
                _box((w / 2 - 0.075, 0.05, 0.3), (0.15, d - 0.1, 0.6))]
    if label == "shelf":
        boards = [_box((0, 0, z), (w - 0.04, d, 0.03)) for z in np.linspace(0.05, h - 0.02, 5)]
        return [_box((-w / 2 + 0.01, 0, h / 2), (0.02, d, h)), _box((w / 2 - 0.01, 0, h / 2), (0.02, d, h))] + boards
    if label == "lamp":
        return [_box((0, 0, 0.015), (0.6 * w, 0.6 * d, 0.03)), _box((0, 0, h * 0.4), (0.03, 0.03, h * 0.75)),
                _box((0, 0, h - 0.1), (w, d, 0.2))]
    if label == "plant":
        return [_box((0, 0, 0.15), (0.7 * w, 0.7 * d, 0.3)), _box((0, 0, 0.3 + (h - 0.3) / 2), (w, d, h - 0.3))]
    if label == "tv":
        return [_box((0, 0, 0.02), (0.3, 0.2, 0.04)), _box((0, 0, 0.04 + (h - 0.04) / 2), (w, d, h - 0.04))]
    return [_box((0, 0, h / 2), (w, d, h))]  # cabinet, nightstand, box, pillow and flat wall objects


class _Placer:
    """Rejection sampling of non-overlapping footprints and wall intervals."""

    def __init__(self, size, rng):
        self.size, self.rng = size, rng
        self.taken: list[tuple[np.ndarray, np.ndarray]] = []
        self.wall_taken: dict[int, list[tuple[float, float, float, float]]] = {k: [] for k in range(4)}

    def free(self, lo, hi, margin=0.08) -> bool:
        return all((lo - margin > h).any() or (hi + margin < lo2).any() for lo2, h in self.taken)

    def wall_frame(self, wall: int, t: float) -> tuple[np.ndarray, float]:
        """Point at distance ``t`` along ``wall`` (on its inner face) and the yaw facing into the room."""
        W, D = self.size[:2]
        return [(np.array([t, 0.0]), 0.0), (np.array([W, t]), math.pi / 2),
                (np.array([W - t, D]), math.pi), (np.array([0.0, D - t]), -math.pi / 2)][wall]

    def wall_length(self, wall: int) -> float:
        return float(self.size[0] if wall % 2 == 0 else self.size[1])

    def wall_free(self, wall: int, a: float, b: float, z0: float, z1: float) -> bool:
        return all(b + 0.1 < a2 or a - 0.1 > b2 or z1 + 0.05 < z2 or z0 - 0.05 > z3
                   for a2, b2, z2, z3 in self.wall_taken[wall])


def _new_object(oid, label, rng, scale: float = 1.0) -> SceneObject:
    cls = CLASSES[label]
    w, d, h = (np.array(cls.size) * scale * rng.uniform(0.9, 1.1, 3)).tolist()
    return SceneObject(oid, label, str(rng.choice(cls.colors)), str(rng.choice(cls.states or ("clean",))),
                       shape_parts(label, w, d, h), np.zeros(3))


def place(obj: SceneObject, how: str, room: Room, placer: _Placer, rng) -> bool:
    """Put ``obj`` somewhere free in ``room`` according to ``how``; False when no spot was found."""
    W, D, H = room.size
    lo, hi = obj.local_bounds()
    for _ in range(60):
        if how == "floor":
            big = obj.label in ("bed", "sofa", "table", "desk")
            obj.yaw = (rng.integers(4) * math.pi / 2 + rng.uniform(-0.14, 0.14)) if big else rng.uniform(0, 2 * math.pi)
            obj.position = np.array([rng.uniform(0, W), rng.uniform(0, D), 0.0])
            flo, fhi = obj.footprint()
            ok = (flo >= INTERIOR_MARGIN).all() and fhi[0] <= W - INTERIOR_MARGIN and fhi[1] <= D - INTERIOR_MARGIN
        elif how == "against":
            obj.wall = int(rng.integers(4))
            t = rng.uniform(0.3, placer.wall_length(obj.wall) - 0.3)
            xy, obj.yaw = placer.wall_frame(obj.wall, t)
            # the object's back (local -y) touches the wall
            normal = np.array([-math.sin(obj.yaw), math.cos(obj.yaw)])
            obj.position = np.array([*(xy + normal * (-lo[1] + 0.01)), 0.0])
            flo, fhi = obj.footprint()
            ok = (flo >= -1e-6).all() and fhi[0] <= W + 1e-6 and fhi[1] <= D + 1e-6 and \
                placer.wall_free(obj.wall, t + lo[0], t + hi[0], 0, hi[2])
        elif how == "wall":
            obj.wall = int(rng.integers(4))
            t = rng.uniform(0.2 - lo[0], placer.wall_length(obj.wall) - 0.2 - hi[0])
            z0 = {"door": 0.0, "window": 0.9, "curtain": 0.75, "picture": 1.3}.get(obj.label, 1.2)
            xy, obj.yaw = placer.wall_frame(obj.wall, t)
            normal = np.array([-math.sin(obj.yaw), math.cos(obj.yaw)])
            obj.position = np.array([*(xy + normal * (-lo[1] + 0.003)), z0])
            ok = z0 + hi[2] < H - 0.05 and placer.wall_free(obj.wall, t + lo[0], t + hi[0], z0, z0 + hi[2])
            flo, fhi = obj.footprint()
            if ok and obj.label == "door":  # keep the floor in front of a door clear
                ok = placer.free(flo, fhi)
            if ok:
                placer.wall_taken[obj.wall].append((t + lo[0], t + hi[0], z0, z0 + hi[2]))
                if obj.label == "door":
                    placer.taken.append((flo, fhi))
                return True
            continue
        else:  # on:<parent id>
            parent = room.by_id()[int(how[3:])]
            plo, phi = parent.local_bounds()
            room_half = (phi[:2] - plo[:2]) / 2 - (hi[:2] - lo[:2]) / 2
            if (room_half < 0).any():
                return False
            local = (plo[:2] + phi[:2]) / 2 + rng.uniform(-room_half, room_half)
            obj.yaw = parent.yaw + rng.uniform(-0.3, 0.3) if obj.label != "tv" else parent.yaw
            c, s = math.cos(parent.yaw), math.sin(parent.yaw)
            obj.position = np.array([parent.position[0] + c * local[0] - s * local[1],
                                     parent.position[1] + s * local[0] + c * local[1], parent.top])
            return True  # stacked objects only need their parent's top
        if ok and placer.free(flo, fhi):
            placer.taken.append((flo, fhi))
            if how == "against":
                placer.wall_taken[obj.wall].append((t + lo[0], t + hi[0], 0, hi[2]))
            return True
    return False


def _furnish(room: Room, placer: _Placer, specs, next_id: int, rng, scale: float) -> int:
    """Place ``(label, count range, placement)`` specs; returns the next free id."""
    for label, (lo, hi), how in specs:
        for _ in range(int(rng.integers(lo, hi + 1))):
            obj = _new_object(next_id, label, rng, scale)
            target = how
            if how.startswith("on:"):
                parents = [o for o in room.objects if o.label == how[3:]]
                if not parents:
                    continue
                target = f"on:{parents[int(rng.integers(len(parents)))].id}"
            if place(obj, target, room, placer, rng):
                obj.placement = target
                room.objects.append(obj)
                next_id += int(rng.integers(1, 3))  # ids need not be contiguous, as in 3RScan
    return next_id


def make_room(rng: np.random.Generator, kind: str | None = None, extra_boxes: int = 0) -> Room:
    """A furnished room of a random (or given) type, plus ``extra_boxes`` boxes on the floor (stress tests)."""
    kind = kind or str(rng.choice(sorted(ROOM_TYPES)))
    size = np.array([rng.uniform(4.8, 7.0), rng.uniform(4.6, 6.0), rng.uniform(2.5, 2.9)])
    W, D, H = size
    t = WALL_THICKNESS
    structure = [("floor", [_box((W / 2, D / 2, -0.01), (W, D, 0.02))]),
                 ("wall", [_box((W / 2, -t / 2, H / 2), (W + 2 * t, t, H))]),
                 ("wall", [_box((W + t / 2, D / 2, H / 2), (t, D, H))]),
                 ("wall", [_box((W / 2, D + t / 2, H / 2), (W + 2 * t, t, H))]),
                 ("wall", [_box((-t / 2, D / 2, H / 2), (t, D, H))]),
                 ("ceiling", [_box((W / 2, D / 2, H + 0.01), (W, D, 0.02))])]
    objects = []
    for i, (label, parts) in enumerate(structure):
        cls = CLASSES[label]
        objects.append(SceneObject(i + 1, label, str(rng.choice(cls.colors)), "clean", parts, np.zeros(3),
                                   placement="structure", wall=i - 1 if label == "wall" else -1))
    room = Room(size, kind, objects)
    placer = _Placer(size, rng)
    next_id = _furnish(room, placer, ROOM_TYPES[kind], len(objects) + 1, rng, 1.0)
    _furnish(room, placer, [("box", (extra_boxes, extra_boxes), "floor")], next_id, rng, 0.5)
    # Unannotated clutter (instance 0) against a wall corner: real scans have unlabelled vertices.
    clutter = SceneObject(0, "", "gray", "", [_box((0, 0, 0.1), (0.3, 0.25, 0.2))],
                          np.array([0.3, 0.3, 0.0]), placement="clutter")
    room.objects.append(clutter)
    return room


def relationships(room: Room) -> list[tuple[int, int, int, str]]:
    """3DSSG-style ``[subject, object, predicate id, predicate]`` implied by the room's construction.

    Pairs may carry several predicates (a lamp on a nightstand is ``standing on`` and ``higher than``).
    """
    pid = {name: i for i, name in enumerate(PREDICATES)}
    objs = [o for o in room.objects if o.id]
    floor = next(o.id for o in objs if o.label == "floor")
    walls = {o.wall: o.id for o in objs if o.label == "wall"}
    out = []

    def add(s, o, name):
        out.append((s, o, pid[name], name))

    for o in objs:
        if o.placement in ("floor", "against"):
            add(o.id, floor, "standing on")
        if o.placement == "against":
            add(o.id, walls[o.wall], "close by")
        if o.placement == "wall":
            add(o.id, walls[o.wall], "hanging on" if o.label in ("curtain", "picture") else "attached to")
        if o.placement.startswith("on:"):
            parent = int(o.placement[3:])
            add(o.id, parent, "lying on" if o.label == "pillow" else "standing on")
            add(o.id, parent, "higher than")
    grounded = [o for o in objs if o.placement in ("floor", "against")]
    for i, a in enumerate(grounded):
        alo, ahi = a.footprint()
        for b in grounded[i + 1:]:
            blo, bhi = b.footprint()
            gap = np.maximum(0, np.maximum(blo - ahi, alo - bhi)).max()
            if gap < 0.8:
                add(a.id, b.id, "close by")
            if a.label == b.label:
                add(a.id, b.id, "same as")
    return out


def attributes(obj: SceneObject) -> dict[str, list[str]]:
    """3DSSG-style attribute words by category for ``obj``."""
    cls = CLASSES[obj.label]
    lo, hi = obj.local_bounds()
    volume = float(np.prod(hi - lo))
    out = {"color": [obj.color], "shape": [cls.shape], "material": [cls.material]}
    if obj.state:
        out["state"] = [obj.state]
    if obj.placement != "structure":
        out["size"] = ["big" if volume > 0.3 else "small"]
    out["lexical"] = {"structure": ["vertical"] if obj.label == "wall" else ["horizontal"],
                      "wall": ["vertical", "flat"]}.get(obj.placement, ["lower"] if obj.top < 1.0 else ["higher"])
    return out


@dataclass
class RoomMesh:
    """Triangle mesh of a room (room frame).

    Attributes:
        vertices: (V, 3) float64.  faces: (F, 3) int32 (outward winding).
        instance: (V,) int64 object id (0 = unannotated clutter).
        segment: (V,) int64 over-segment id (arbitrary, non-contiguous).
        rgb: (V, 3) uint8 appearance colour.  material: (V,) int8 texture pattern code.
    """

    vertices: np.ndarray
    faces: np.ndarray
    instance: np.ndarray
    segment: np.ndarray
    rgb: np.ndarray
    material: np.ndarray


PATTERNS = {"wooden": 1, "fabric": 2}  # anything else: plain


def _box_faces(centre, half, detail):
    """Six tessellated faces of a box: list of (vertices (n, 3), faces (m, 3), tile (n, 2)) per face."""
    out = []
    for axis in range(3):
        u_ax, v_ax = [a for a in range(3) if a != axis]
        for sign in (-1.0, 1.0):
            # at least 2×2 cells: even a one-box object keeps ≥ 50 vertices, like real scanned objects
            nu = max(2, math.ceil(2 * half[u_ax] * detail))
            nv = max(2, math.ceil(2 * half[v_ax] * detail))
            us = np.linspace(-half[u_ax], half[u_ax], nu + 1)
            vs = np.linspace(-half[v_ax], half[v_ax], nv + 1)
            gu, gv = np.meshgrid(us, vs, indexing="ij")
            pts = np.zeros((gu.size, 3))
            pts[:, axis] = sign * half[axis]
            pts[:, u_ax], pts[:, v_ax] = gu.ravel(), gv.ravel()
            idx = np.arange(gu.size).reshape(nu + 1, nv + 1)
            a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
            tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
            # outward normal: (u × v) must point along sign·axis, else flip the winding
            if np.cross(np.eye(3)[u_ax], np.eye(3)[v_ax])[axis] * sign < 0:
                tris = tris[:, ::-1]
            tile = np.stack([np.floor((gu.ravel() + half[u_ax]) / 1.5), np.floor((gv.ravel() + half[v_ax]) / 1.5)], 1)
            out.append((pts + centre, tris, tile))
    return out


def build_mesh(room: Room, detail: float, rng: np.random.Generator) -> RoomMesh:
    """Tessellate every object (``detail`` grid cells per metre) into one labelled mesh."""
    verts, faces, inst, seg, rgb, mat = [], [], [], [], [], []
    n = 0
    next_segment = int(rng.integers(1, 50))
    for obj in room.objects:
        m = obj.matrix
        base = np.array(COLOR_RGB.get(obj.color, (128, 128, 128)), float) * rng.uniform(0.85, 1.1)
        code = PATTERNS.get(CLASSES[obj.label].material if obj.id else "", 0)
        for centre, half in obj.parts:
            for pts, tris, tile in _box_faces(centre, half, detail):
                world = (pts @ obj.deform.T) @ m[:3, :3].T + m[:3, 3]
                verts.append(world)
                faces.append(tris + n)
                n += len(pts)
                _, tile_id = np.unique(tile, axis=0, return_inverse=True)
                seg.append(next_segment + 3 * tile_id.ravel())
                next_segment += 3 * (int(tile_id.max()) + 1) + int(rng.integers(1, 4))
                inst.append(np.full(len(pts), obj.id))
                rgb.append(np.tile(np.clip(base, 0, 255).astype(np.uint8), (len(pts), 1)))
                mat.append(np.full(len(pts), code, np.int8))
    return RoomMesh(np.concatenate(verts), np.concatenate(faces).astype(np.int32), np.concatenate(inst),
                    np.concatenate(seg), np.concatenate(rgb), np.concatenate(mat))


def camera_path(room: Room, frames: int, rng: np.random.Generator) -> np.ndarray:
    """(frames, 4, 4) upright camera-to-world poses (OpenCV axes) on a loop near the walls, looking in."""
    W, D, _ = room.size
    r = CAMERA_RING
    perimeter = 2 * (W + D - 4 * r)
    start, span = rng.uniform(0, perimeter), perimeter * rng.uniform(0.6, 0.9)
    height = rng.uniform(1.25, 1.6)
    target0 = np.array([W / 2, D / 2, 0.8]) + np.append(rng.normal(0, 0.3, 2), 0)
    poses = []
    for k in range(frames):
        s = (start + span * k / max(frames - 1, 1)) % perimeter
        legs = [W - 2 * r, D - 2 * r, W - 2 * r, D - 2 * r]
        corners = [np.array(p) for p in ((r, r), (W - r, r), (W - r, D - r), (r, D - r))]
        for leg, (a, b) in zip(legs, zip(corners, corners[1:] + corners[:1])):
            if s <= leg:
                xy = a + (b - a) * (s / leg)
                break
            s -= leg
        eye = np.array([*xy, height + 0.05 * math.sin(k / 3)])
        target = target0 + np.array([0.6 * math.sin(k / 4), 0.6 * math.cos(k / 5), 0.25 * math.sin(k / 2.5)])
        poses.append(look_at(eye, target, roll=rng.normal(0, 0.04)))
    return np.array(poses)


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """(4, 4) camera-to-world for a camera at ``eye`` looking at ``target``, world +Z up, OpenCV axes."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], 1)
    pose[:3, 3] = eye
    return pose


@dataclass
class RescanChanges:
    """What changed from a reference room to its rescan (3RScan.json ``rigid``/``nonrigid``/``removed``)."""

    rigid: dict[int, np.ndarray]  # id → (4, 4) reference → rescan transform, reference frame
    nonrigid: list[int]
    removed: list[int]
    added: list[int]


def make_rescan(room: Room, rng: np.random.Generator) -> tuple[Room, RescanChanges]:
    """The same room scanned later: some objects moved rigidly, one removed, one deformed, one new."""
    objs = [replace(o, parts=list(o.parts), position=o.position.copy(), deform=o.deform.copy())
            for o in room.objects]
    new = Room(room.size.copy(), room.kind, objs)
    has_children = {int(o.placement[3:]) for o in objs if o.placement.startswith("on:")}
    leaves = [o for o in objs if o.id and o.placement != "structure" and o.id not in has_children]
    movable = [o for o in leaves if o.placement == "floor" and o.label in ("chair", "plant", "box", "lamp")]
    changes = RescanChanges({}, [], [], [])
    placer = _Placer(new.size, rng)
    for o in objs:
        if o.placement in ("floor", "against") or o.label == "door":
            placer.taken.append(o.footprint())
    for o in [movable[i] for i in rng.permutation(len(movable))[:2]]:
        before = o.matrix
        placer.taken.pop(next(k for k, t in enumerate(placer.taken) if np.allclose(t[0], o.footprint()[0])))
        if place(o, "floor", new, placer, rng):
            changes.rigid[o.id] = o.matrix @ np.linalg.inv(before)
        else:  # no free spot: leave it where it was
            o.position, o.yaw = before[:3, 3].copy(), math.atan2(before[1, 0], before[0, 0])
            placer.taken.append(o.footprint())
    rest = [o for o in leaves if o.id not in changes.rigid]
    removable = [o for o in rest if o.label in ("box", "pillow", "lamp", "plant", "picture")]
    if removable:
        gone = removable[int(rng.integers(len(removable)))]
        new.objects.remove(gone)
        changes.removed.append(gone.id)
    rest = [o for o in rest if o.id not in changes.removed]
    deformable = [o for o in rest if o.label in ("pillow", "curtain", "bed", "sofa", "plant")] or rest
    if deformable:
        o = deformable[int(rng.integers(len(deformable)))]
        o.deform = np.diag([rng.uniform(1.05, 1.15), rng.uniform(0.9, 1.0), rng.uniform(0.7, 0.85)])
        o.deform[0, 2] = 0.1  # a sheared, flattened shape: no rigid transform explains it
        changes.nonrigid.append(o.id)
    box = _new_object(max(o.id for o in objs) + 1, "box", rng)
    if place(box, "floor", new, placer, rng):
        box.placement = "floor"
        new.objects.insert(-1, box)
        changes.added.append(box.id)
    return new, changes
