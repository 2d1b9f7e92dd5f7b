"""Pictures assert content (an overlay pixel is its object's colour, a contact sheet holds K tiles,
a rigid move is drawn as an arrow), and the HTML report is opened in a real headless Chromium."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("matplotlib")

from sgprep.config import load_config  # noqa: E402
from sgprep.datasets import open_dataset  # noqa: E402
from sgprep.graphs.build import run as build_graphs  # noqa: E402
from sgprep.products.project import run as project  # noqa: E402
from sgprep.viz import pictures  # noqa: E402
from sgprep.viz.colors import CHANGE_COLORS, object_color  # noqa: E402
from sgprep.viz.report import _page, write_report  # noqa: E402


@pytest.fixture(scope="module")
def shards(rscan_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("viz")
    cfg = load_config("3rscan", root=str(rscan_root), out=str(out))
    project(cfg)
    build_graphs(cfg)
    data = open_dataset("3rscan", rscan_root)
    rescan = next(s for s in data.scan_ids() if data.scan(s).reference().scan_id != s)
    return out, data, data.scan(rescan)


def test_colours_depend_on_room_and_instance_only(shards):
    _, data, scan = shards
    ref = scan.reference()
    assert ref.room_id == scan.room_id and object_color(ref.room_id, 7) == object_color(scan.room_id, 7)
    assert object_color("a", 7) != object_color("b", 7) and object_color("a", 0) == (0, 0, 0)


def test_the_overlay_pixel_is_its_objects_colour(shards):
    out, _, scan = shards
    cam = pictures.projection_camera(scan, None)
    frame = next(iter(scan.frames()))
    image = pictures.frame_picture(out, "3rscan", scan, frame.index, None, (9, 16))
    ids = pictures.render(scan, frame, cam)[0]
    raw = frame.color()
    for v, u in [(3, 3), (20, 200), (150, 40)]:  # away from the grid lines and the labels
        k = int(ids[v, u])
        expected = (0.45 * raw[v, u] + 0.55 * np.array(object_color(scan.room_id, k))).astype(np.uint8) if k \
            else raw[v, u]
        np.testing.assert_array_equal(image[u, cam.height - 1 - v], expected)  # upright: raw (u, v) → (H−1−v, u)
    assert image.shape[0] == cam.width and image.shape[1] > cam.height  # upright, plus the legend


def test_the_contact_sheet_holds_one_tile_per_top_view(shards):
    out, _, scan = shards
    rows = pq.read_table(out / "3rscan" / "object_views" / f"part-{scan.scan_id}.parquet").to_pylist()
    obj = max(rows, key=lambda r: len(r["views"]))
    k = len(obj["views"])
    sheet = pictures.object_sheet(out, "3rscan", scan, obj["object_id"], None, tile=320)
    tiles = [sheet[r:r + 320, c:c + 320] for r in range(0, sheet.shape[0], 320) for c in range(0, sheet.shape[1], 320)]
    assert sum(t.any() for t in tiles) == k and k > 1
    color = np.array(object_color(scan.room_id, obj["object_id"]))
    assert (np.abs(tiles[0].astype(int) - color).sum(-1) < 40).any()  # the crops are drawn in its colour


def test_changes_draw_rigid_moves_as_arrows(shards):
    out, _, scan = shards
    rows = pq.read_table(out / "3rscan" / "correspondences" / f"part-{scan.scan_id}.parquet").to_pylist()
    assert any(r["change"] == "rigid" for r in rows)
    image = pictures.changes_picture(out, "3rscan", scan)
    half = image.shape[1] // 2
    rigid = (image == CHANGE_COLORS["rigid"]).all(-1)
    assert rigid[:, half:].sum() > rigid[:, :half].sum() > 0  # the arrows go on the rescan's panel
    assert pictures.changes_picture(out, "3rscan", scan.reference()) is None


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def _open(browser, page):
    """The DOM after load and the browser's console lines, from headless Chromium."""
    result = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                             "--v=0", "--virtual-time-budget=5000", "--dump-dom", page.as_uri()],
                            capture_output=True, text=True, timeout=120)
    return result.stdout, [line for line in result.stderr.splitlines() if "CONSOLE" in line]


def test_the_report_opens_in_a_real_browser(shards, tmp_path):
    browser = _chromium()
    if browser is None:
        pytest.skip("no Chromium on this machine: install Debian's 'chromium' package (.ci/run does)")
    out, _, scan = shards
    index = write_report(out)
    page = index.parent / "3rscan" / scan.scan_id / "index.html"
    for path, must_show in ((index, scan.scan_id), (page, scan.scan_id)):
        dom, console = _open(browser, path)
        assert 'data-broken="0"' in dom and 'data-images="0"' not in dom and "data-images" in dom, dom[:500]
        assert must_show in dom and console == [], console
    shot = tmp_path / "page.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--window-size=1200,900",
                    f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=120)
    import cv2

    pixels = cv2.imread(str(shot))
    assert pixels is not None and pixels.std() > 10  # something was rendered
    control = tmp_path / "control.html"  # the checks fail where they must
    control.write_text(_page("control", "<img src='missing.png'><script>console.error('broken')</script>"))
    dom, console = _open(browser, control)
    assert 'data-broken="1"' in dom and any("broken" in line for line in console)


def test_the_glb_holds_the_coloured_mesh_and_one_frustum_per_frame(shards, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    from sgprep.viz.export import scan_glb

    _, _, scan = shards
    scene = trimesh.load(scan_glb(scan, tmp_path / "scan.glb"), force="scene")
    frames = [f for f in scan.frames() if not f.pose_problem]
    assert len([n for n in scene.geometry if n.startswith("frame-")]) == len(frames)
    mesh = scene.geometry["mesh"]
    source = scan.mesh()
    assert len(mesh.vertices) == len(source.points)
    k = int(source.instance[np.flatnonzero(source.instance)[0]])
    i = int(np.flatnonzero(source.instance == k)[0])
    assert tuple(mesh.visual.vertex_colors[i][:3]) == object_color(scan.room_id, k)


def test_saved_id_maps_are_used_and_agree_with_the_reprojection(rscan_root, tmp_path):
    out = tmp_path / "out"
    project(load_config("3rscan", root=str(rscan_root), out=str(out), sets={"project.save_id_maps": True}))
    scan = open_dataset("3rscan", rscan_root).scan(open_dataset("3rscan", rscan_root).scan_ids()[0])
    cam = pictures.projection_camera(scan, None)
    frame = next(iter(scan.frames()))
    saved = pictures.id_map(out, "3rscan", scan, frame, cam)
    np.testing.assert_array_equal(saved, pictures.render(scan, frame, cam)[0])


def test_the_depth_picture_shows_where_rendered_and_sensor_depth_agree(shards):
    _, _, scan = shards
    frame = next(iter(scan.frames()))
    image = pictures.depth_picture(scan, frame.index, None, 0.05)
    third = image.shape[1] // 3
    error = image[:, 2 * third:]
    white, red = (error == 255).all(-1).sum(), (error == (220, 30, 30)).all(-1).sum()
    assert white > 10 * max(red, 1)  # the sample's poses are right: depth agrees almost everywhere
    strict = pictures.depth_picture(scan, frame.index, None, 1e-9)[:, 2 * third:]  # the control: no tolerance
    assert (strict == (220, 30, 30)).all(-1).sum() > (strict == 255).all(-1).sum()
