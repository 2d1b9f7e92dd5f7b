"""Pictures assert content (an overlay pixel is its object's colour, a contact sheet holds K tiles,
a rigid move is drawn as an arrow) and legibility (object colours of a room far apart in CIEDE2000,
text inside the box it was measured for, labels that do not overlap), the CLI's one-line errors,
and the HTML report is opened in a real headless Chromium."""

from __future__ import annotations

import colorsys
import hashlib
import json
import re
import shutil
import subprocess
import sys

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("matplotlib")

import cv2  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from sgprep.cli import app  # noqa: E402
from sgprep.config import load_config  # noqa: E402
from sgprep.datasets import open_dataset  # noqa: E402
from sgprep.graphs.build import run as build_graphs  # noqa: E402
from sgprep.graphs.relations import STRUCTURE  # noqa: E402
from sgprep.products.project import run as project  # noqa: E402
from sgprep.viz import pictures, plans, text  # noqa: E402
from sgprep.viz.colors import CHANGE_COLORS, PALETTE, object_color  # noqa: E402
from sgprep.viz.report import _page, write_report  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
MIN_DELTA_E = 13.0  # CIEDE2000 between any two object colours of one room (docs/gallery.md)


@pytest.fixture(scope="module")
def shards(rscan_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("viz")
    cfg = load_config("3rscan", root=str(rscan_root), out=str(out))
    project(cfg)
    build_graphs(cfg)
    data = open_dataset("3rscan", rscan_root)
    rescan = next(s for s in data.scan_ids() if data.scan(s).reference().scan_id != s)
    return out, data, data.scan(rescan)


def lab(rgb) -> np.ndarray:
    """(..., 3) sRGB uint8 → CIELAB (D65)."""
    c = np.asarray(rgb, float) / 255
    c = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = c @ np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]).T
    f = xyz / [0.95047, 1.0, 1.08883]
    f = np.where(f > (6 / 29) ** 3, np.cbrt(f), f / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def delta_e2000(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """CIEDE2000 between Lab colours (..., 3) (Sharma, Wu, Dalal 2005)."""
    (l1, a1, b1), (l2, a2, b2) = np.moveaxis(x, -1, 0), np.moveaxis(y, -1, 0)
    cm = (np.hypot(a1, b1) + np.hypot(a2, b2)) / 2
    g = 0.5 * (1 - np.sqrt(cm ** 7 / (cm ** 7 + 25.0 ** 7)))
    a1, a2 = (1 + g) * a1, (1 + g) * a2
    c1, c2 = np.hypot(a1, b1), np.hypot(a2, b2)
    h1, h2 = np.degrees(np.arctan2(b1, a1)) % 360, np.degrees(np.arctan2(b2, a2)) % 360
    dh = h2 - h1
    dh = np.where(c1 * c2 == 0, 0, np.where(dh > 180, dh - 360, np.where(dh < -180, dh + 360, dh)))
    big_dh = 2 * np.sqrt(c1 * c2) * np.sin(np.radians(dh / 2))
    lm, cp, hs = (l1 + l2) / 2, (c1 + c2) / 2, h1 + h2
    hm = np.where(c1 * c2 == 0, hs, np.where(np.abs(h1 - h2) <= 180, hs / 2,
                                             np.where(hs < 360, (hs + 360) / 2, (hs - 360) / 2)))
    t = (1 - 0.17 * np.cos(np.radians(hm - 30)) + 0.24 * np.cos(np.radians(2 * hm))
         + 0.32 * np.cos(np.radians(3 * hm + 6)) - 0.20 * np.cos(np.radians(4 * hm - 63)))
    rt = -np.sin(np.radians(60 * np.exp(-(((hm - 275) / 25) ** 2)))) * 2 * np.sqrt(cp ** 7 / (cp ** 7 + 25.0 ** 7))
    sl = 1 + 0.015 * (lm - 50) ** 2 / np.sqrt(20 + (lm - 50) ** 2)
    sc, sh = 1 + 0.045 * cp, 1 + 0.015 * cp * t
    return np.sqrt(((l2 - l1) / sl) ** 2 + ((c2 - c1) / sc) ** 2 + (big_dh / sh) ** 2
                   + rt * ((c2 - c1) / sc) * (big_dh / sh))


def room_instances() -> dict[tuple[str, str], set[int]]:
    """(dataset, room) → every annotated instance id of its scans, over the bundled sample."""
    rooms: dict = {}
    for name in ("3rscan", "scannet"):
        data = open_dataset(name, SAMPLE / name)
        for scan_id in data.scan_ids():
            scan = data.scan(scan_id)
            rooms.setdefault((name, scan.room_id), set()).update(i for i in scan.objects() if i)
    return rooms


def min_room_distance(color) -> float:
    """The smallest CIEDE2000 between two object colours of one room of the sample under ``color``."""
    worst = np.inf
    for (_, room), ids in room_instances().items():
        colours = lab([color(room, i) for i in sorted(ids)])
        d = delta_e2000(colours[:, None], colours[None])
        worst = min(worst, d[~np.eye(len(ids), dtype=bool)].min())
    return worst


def test_delta_e2000_matches_the_published_test_pairs():
    pairs = [((50, 2.6772, -79.7751), (50, 0, -82.7485), 2.0425), ((50, 3.1571, -77.2803), (50, 0, -82.7485), 2.8615),
             ((50, 2.8361, -74.02), (50, 0, -82.7485), 3.4412), ((50, -1.3802, -84.2814), (50, 0, -82.7485), 1.0)]
    for x, y, expected in pairs:
        assert delta_e2000(np.array(x, float), np.array(y, float)) == pytest.approx(expected, abs=1e-4)


def test_the_objects_of_every_sample_room_have_distinct_colours():
    palette = lab(PALETTE)
    d = delta_e2000(palette[:, None], palette[None])
    assert d[~np.eye(len(PALETTE), dtype=bool)].min() >= MIN_DELTA_E
    assert min_room_distance(object_color) >= MIN_DELTA_E

    def hashed_hsv(room, instance):  # the control: sgprep's former hashed hues collide within a room
        digest = hashlib.sha256(f"{room}/{instance}".encode()).digest()
        hsv = (int.from_bytes(digest[:4], "little") / 2 ** 32, 0.55 + 0.4 * digest[4] / 255, 0.75 + 0.25 * digest[5] / 255)
        return tuple(int(round(255 * c)) for c in colorsys.hsv_to_rgb(*hsv))

    assert min_room_distance(hashed_hsv) < MIN_DELTA_E


def test_colours_depend_on_room_and_instance_only(shards):
    _, data, scan = shards
    ref = scan.reference()
    assert ref.room_id == scan.room_id and object_color(ref.room_id, 7) == object_color(scan.room_id, 7)
    assert object_color("a", 7) != object_color("b", 7) and object_color("a", 0) == (0, 0, 0)


def _inside(words: str, thickness: int | None) -> bool:
    """Whether ``words`` at (10, 35), scale 0.4, stay inside :func:`text.box`'s box: drawn by
    :func:`text.draw` (None) or by a bare ``putText`` of ``thickness``."""
    img = np.zeros((60, 400, 3), np.uint8)
    if thickness is None:
        x0, y0, x1, y1 = text.draw(img, words, (10, 35), 0.4, (255, 255, 255), None)
    else:
        x0, y0, x1, y1 = text.box(words, (10, 35), 0.4)
        cv2.putText(img, words, (10, 35), text.FONT, 0.4, (255, 255, 255), thickness, cv2.LINE_AA)
    inside = np.zeros(img.shape[:2], bool)
    inside[y0:y1, x0:x1] = True
    return img.any(-1)[inside].any() and not img.any(-1)[~inside].any()


@pytest.mark.parametrize("words", ["vis 0.89", "frame 0  340460 px  vis 0.89", "pose QA: worst frame 8 (agreement 1.00)"])
def test_text_stays_inside_the_box_it_was_measured_for(words):
    """OpenCV 5 draws thick strokes wider than thin ones: one stroke, measured, fits its box."""
    assert 4 <= int(cv2.__version__.split(".")[0]) <= 5  # the range pyproject.toml allows
    assert _inside(words, None)


def test_a_thick_shadow_leaks_out_of_the_box():
    """The control: sgprep's former thick black shadow under the text is wider than the text."""
    assert not _inside("frame 0  340460 px  vis 0.89", 3)


def test_the_overlay_pixel_is_its_objects_colour(shards):
    out, _, scan = shards
    cam = pictures.projection_camera(scan, None)
    frame = next(iter(scan.frames()))
    image = pictures.frame_picture(out, "3rscan", scan, frame.index, None, (9, 16))
    band = image.shape[0] - cam.width  # the title above the upright frame
    ids = pictures.render(scan, frame, cam)[0]
    raw = frame.color()
    for v, u in [(3, 3), (20, 200), (150, 50)]:  # away from the grid lines and the labels
        k = int(ids[v, u])
        expected = (0.45 * raw[v, u] + 0.55 * np.array(object_color(scan.room_id, k))).astype(np.uint8) if k \
            else raw[v, u]
        np.testing.assert_array_equal(image[band + u, cam.height - 1 - v], expected)  # upright: (u, v) → (H−1−v, u)
    assert 0 < band < 80 and image.shape[1] == cam.height + pictures.LEGEND_W  # a title, upright, a legend


def test_small_patches_are_enlarged_until_their_text_fits(tmp_path):
    cfg = load_config("scannet", root=str(SAMPLE / "scannet"), out=str(tmp_path))
    data = open_dataset("scannet", SAMPLE / "scannet")
    scan = data.scan(data.scan_ids()[0])
    cam, grid = pictures.projection_camera(scan, cfg.project.resolution), cfg.project.patch_grid
    k = pictures.enlargement(cam, grid)
    assert min(cam.height / grid[0], cam.width / grid[1]) < pictures.MIN_CELL <= k * min(cam.height / grid[0],
                                                                                         cam.width / grid[1])
    rscan = load_config("3rscan").project.patch_grid  # the control: 3RScan's 60-px patches stay as they are
    assert pictures.enlargement(pictures.projection_camera(open_dataset("3rscan", SAMPLE / "3rscan").scan(
        open_dataset("3rscan", SAMPLE / "3rscan").scan_ids()[0]), None), rscan) == 1


def test_the_contact_sheet_holds_one_tile_per_top_view_and_no_black_margin(shards):
    out, _, scan = shards
    obj = pictures.most_seen(out, "3rscan", scan)
    rows = pq.read_table(out / "3rscan" / "object_views" / f"part-{scan.scan_id}.parquet").to_pylist()
    k = len(next(r for r in rows if r["object_id"] == obj)["views"])
    tiles = pictures.object_tiles(out, "3rscan", scan, obj, None)
    assert len(tiles) == k > 1
    color = np.array(object_color(scan.room_id, obj))
    assert (np.abs(tiles[0].astype(int) - color).sum(-1) < 40).any()  # the crops are drawn in its colour
    sheet = pictures.object_sheet(out, "3rscan", scan, obj, None)
    assert (sheet.max(axis=(0, 2)) == 0).mean() < 0.02  # no black column bands beside upright frames


def test_object_pictures_default_to_the_most_seen_object_that_is_not_structure(shards):
    out, _, scan = shards
    labels = {i: o.label for i, o in scan.objects().items()}
    everything = pictures.seen_objects(out, "3rscan", scan, structure=True)
    assert labels[everything[0]] in STRUCTURE  # the control: by views alone, structure wins
    assert labels[pictures.most_seen(out, "3rscan", scan)] not in STRUCTURE


def test_graph_labels_do_not_overlap(shards):
    out, _, scan = shards
    nodes = plans.plan_nodes(out, "3rscan", scan, None)
    pix = plans.plan_scale([nodes], 640)
    _, layout = plans.draw_panel(out, "3rscan", scan, nodes, None, pix, 640)
    fixed, labels = layout.taken[:1 + len(nodes)], layout.taken[1 + len(nodes):]  # the title and nodes first
    overlaps = [(a, b) for n, a in enumerate(labels) for b in fixed + labels[n + 1:]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]]
    assert overlaps == [] and len(labels) > len(nodes)
    naive = [text.box(f"{i} {n['label']}", next(plans.label_origins(pix(n["xy"]), f"{i} {n['label']}", 0)),
                      plans.NODE_SCALE) for i, n in nodes.items()]  # the control: every label right of its node
    assert any(a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3] for n, a in enumerate(naive)
               for b in naive[n + 1:])


def test_changes_draw_rigid_moves_as_arrows_and_a_legend(shards):
    out, _, scan = shards
    rows = pq.read_table(out / "3rscan" / "correspondences" / f"part-{scan.scan_id}.parquet").to_pylist()
    assert any(r["change"] == "rigid" for r in rows)
    image = plans.changes_picture(out, "3rscan", scan)
    plan, legend = image[-30 - 640:-30], image[-30:]
    half = plan.shape[1] // 2
    rigid = (plan == CHANGE_COLORS["rigid"]).all(-1)
    assert rigid[:, half:].sum() > rigid[:, :half].sum() > 0  # the arrows go on the rescan's panel
    for color in CHANGE_COLORS.values():
        assert (legend == color).all(-1).any()
    assert plans.changes_picture(out, "3rscan", scan.reference()) is None


def test_changes_draw_a_removed_object_too_small_for_a_node(shards, tmp_path):
    """Graphs rebuilt with min_points one above the smallest removed object's vertex count: it has no
    node, and is still drawn in the removed red on the reference's panel (control: it has no node)."""
    out, data, scan = shards
    rows = pq.read_table(out / "3rscan" / "correspondences" / f"part-{scan.scan_id}.parquet").to_pylist()
    ref = scan.reference()
    vertices = {r["reference_object_id"]: int((ref.mesh().instance == r["reference_object_id"]).sum())
                for r in rows if r["change"] == "removed"}
    assert vertices, "the generated rescan removes an object"
    small = min(vertices, key=vertices.get)
    copy = Path(shutil.copytree(out, tmp_path / "out"))
    cfg = load_config("3rscan", root=str(data.root), out=str(copy),
                      **{"graphs.min_points": vertices[small] + 1})
    build_graphs(cfg, force=True)
    assert small not in plans.plan_nodes(copy, "3rscan", ref, None)  # the control: no node to draw
    image = plans.changes_picture(copy, "3rscan", scan)
    plan = image[-30 - 640:-30]
    removed = (plan[:, :plan.shape[1] // 2] == CHANGE_COLORS["removed"]).all(-1)
    assert removed.sum() > 50  # a filled node disc (radius 6) at least


def viz(*args):
    return CliRunner().invoke(app, ["viz", *map(str, args)])


def one_line(result) -> str:
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1, result.output
    return lines[0]


def test_viz_says_which_frames_and_scans_there_are(shards, tmp_path):
    out, data, scan = shards
    done = sorted(pq.read_table(out / "3rscan" / "patches" / f"part-{scan.scan_id}.parquet").column("frame_idx")
                  .to_pylist())
    line = one_line(viz("frame", "-d", "3rscan", "--scan", scan.scan_id, "--frame", 99, "--out", out, "--to", tmp_path))
    assert "99" in line and f"{done[0]}-{done[-1]}" in line
    line = one_line(viz("frame", "-d", "3rscan", "--out", out, "--to", tmp_path))
    assert "--scan" in line and all(s in line for s in data.scan_ids())
    # no --root: the root is the one the manifest names, not the bundled sample
    ok = viz("frame", "-d", "3rscan", "--scan", scan.scan_id, "--frame", done[-1], "--out", out, "--to", tmp_path)
    assert ok.exit_code == 0 and (tmp_path / f"{scan.scan_id}-frame.png").is_file(), ok.output
    wrong = viz("frame", "-d", "3rscan", "--scan", scan.scan_id, "--out", out, "--root", SAMPLE / "3rscan")
    assert "contradicts" in one_line(wrong)  # OUT's labels are of its own root: another --root is refused


def test_viz_without_its_extra_names_it(shards, tmp_path, monkeypatch):
    out, _, scan = shards
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "trimesh", None)
    for name, kind, args in (("matplotlib", "stats", ()), ("trimesh", "glb", ("--scan", scan.scan_id))):
        line = one_line(viz(kind, "-d", "3rscan", *args, "--out", out, "--to", tmp_path))
        assert line == f"error: {name}: is not installed. pip install 'sgprep[viz]'", line


def test_viz_changes_on_a_dataset_without_rescans_says_so(tmp_path):
    scan_id = open_dataset("scannet", SAMPLE / "scannet").scan_ids()[0]
    line = one_line(viz("changes", "-d", "scannet", "--scan", scan_id, "--root", SAMPLE / "scannet", "--out", tmp_path))
    assert "scannet has no reference scans" in line


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def _open(browser, page, fragment=""):
    """The DOM after load and the browser's console lines, from headless Chromium."""
    result = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                             "--v=0", "--virtual-time-budget=5000", "--dump-dom", page.as_uri() + fragment],
                            capture_output=True, text=True, timeout=120)
    return result.stdout, [line for line in result.stderr.splitlines() if "CONSOLE" in line]


@pytest.fixture(scope="module")
def report(shards):
    """``sgprep report OUT``: the index, the progress calls (done, total) and what it printed."""
    import sgprep.viz.report as module

    out, _, _ = shards
    calls = []

    def recorded(folder, on_progress, damaged, **kw):
        return write_report(folder, damaged=damaged, on_progress=lambda done, total: (calls.append((done, total)),
                                                                                      on_progress(done, total)), **kw)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(module, "write_report", recorded)
        result = CliRunner().invoke(app, ["report", str(out)])
    assert result.exit_code == 0, result.output
    return out / "report" / "index.html", calls, result.output


def test_the_report_reports_progress_and_pages_read_as_sentences(shards, report):
    out, data, scan = shards
    index, calls, printed = report
    n = len(json.loads((out / "manifest.json").read_text())["datasets"]["3rscan"]["project"]["scans"])
    assert calls == [(k, n) for k in range(n + 1)]
    assert printed.startswith(f"writing the report of {n} scans")  # said at once, not after the wait
    page = (index.parent / "3rscan" / scan.scan_id / "index.html").read_text()
    shown = re.sub(r"<(script|style)>.*?</\1>", "", page, flags=re.S)
    assert not re.search(r"[{}\[\]]", re.sub(r"<[^>]+>", "", shown))  # no raw JSON
    assert f"../{scan.reference().scan_id}/index.html" in page and "all scans" in page  # links, navigation
    images = re.findall(r"<img src='([^']+)'", page)
    assert images and all(i.startswith(("thumb-", "strip-")) for i in images)  # light: thumbnails only
    assert all((index.parent / "3rscan" / scan.scan_id / i).stat().st_size < 60_000 for i in images)
    assert len(re.findall(r"<a href='(frame|object|graph|changes|pose-qa)[^']*'>", page)) >= 5  # full ones on click


def test_warnings_are_amber_and_failures_red(shards, report):
    """A healthy scan's warnings ("objects never visible") get their own colour, not the failures' red."""
    index = report[0].read_text()
    warned = re.findall(r"<span class='(\w+)'>(?:frames skipped|objects never visible)", index)
    assert warned and set(warned) == {"warn"}, warned
    assert ".warn{" in index and ".bad{" in index
    from sgprep.viz.report import _failed_row

    assert "<span class='bad'>failed: boom" in _failed_row("3rscan", "train", "s", {"error": "boom"})  # the control


def test_the_report_opens_in_a_real_browser(shards, report, tmp_path):
    browser = _chromium()
    if browser is None:
        pytest.skip("no Chromium on this machine: install Debian's 'chromium' package (.ci/run does)")
    out, data, scan = shards
    index = report[0]
    page = index.parent / "3rscan" / scan.scan_id / "index.html"
    for path, must_show in ((index, scan.scan_id), (page, scan.scan_id)):
        dom, console = _open(browser, path)
        assert 'data-broken="0"' in dom and 'data-images="0"' not in dom and "data-images" in dom, dom[:500]
        assert must_show in dom and console == [], console
    dom, _ = _open(browser, index)
    body = dom[dom.index("<tbody>"):dom.index("</tbody>")]
    assert body.count("<tr") == len(data.scan_ids()) and "hidden" not in body  # one row per scan
    dom, console = _open(browser, index, f"#q={scan.scan_id}")  # the filter keeps one scan's row
    rows = re.findall(r"<tr( hidden(?:=\"\")?)?>", dom[dom.index("<tbody>"):dom.index("</tbody>")])
    assert len(rows) == len(data.scan_ids()) and sum(not r for r in rows) == 1 and console == []
    shot = tmp_path / "page.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--window-size=1200,900",
                    f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=120)
    pixels = cv2.imread(str(shot))
    assert pixels is not None and pixels.std() > 10  # something was rendered
    control = tmp_path / "control.html"  # the checks fail where they must
    control.write_text(_page("control", "<img src='missing.png'><script>console.error('broken')</script>"))
    dom, console = _open(browser, control)
    assert 'data-broken="1"' in dom and any("broken" in line for line in console)


def _methods_report() -> dict:
    """A methods report in `sgprep evaluate`'s layout per method: a model and image-db, test split."""
    def method(r1, ms, mb):
        row = {"R@1": r1, "R@3": 0.7, "R@5": 0.9, "chance_R@1": 0.1, "chance_R@3": 0.3, "chance_R@5": 0.5,
               "queries": 20, "candidates_min": 10, "candidates_max": 10}
        return {"retrieval": {"test": {"temporal": {"N10": row}}, "val": {"temporal": {"N10": {**row, "R@1": 1.0}}}},
                "headline": "test", "storage_mb_per_scene": mb, "retrieval_ms_per_query": {"N10": ms}}
    return {"methods": {"image-db": method(0.4, 3.25, 47.8), "model": method(0.5, 0.3, 0.044)}, "dataset": "3rscan"}


def _methods_html(index: Path) -> list[list[str]]:
    """The cells of the index's methods table, row by row (header first); [] without one."""
    page = index.read_text()
    if "<table class='methods'>" not in page:
        return []
    table = page.split("<table class='methods'>")[1].split("</table>")[0]
    return [re.findall(r"<t[hd][^>]*>(.*?)</t[hd]>", row) for row in re.findall(r"<tr>(.*?)</tr>", table)]


def test_the_report_shows_the_methods_table_and_warns_once_for_a_damaged_one(shards, report):
    import html as markup

    from sgprep.baselines.run import REPORT, save_report
    from sgprep.baselines.table import methods_table

    out = shards[0]
    assert _methods_html(report[0]) == []  # control: no methods report in OUT, no table
    path = save_report(out, "3rscan", _methods_report())
    try:
        result = CliRunner().invoke(app, ["report", str(out)])
        assert result.exit_code == 0 and "warning" not in result.output, result.output
        header, rows, _ = methods_table(_methods_report())
        shown = [[markup.unescape(c) for c in row] for row in _methods_html(report[0])]
        assert shown == [header, *rows] and [r[0] for r in shown[1:]] == ["model", "image-db", "chance"]
        assert shown[1][header.index("10 temporal")] == "50.0/70.0/90.0" and shown[2][-1] == "47.800"  # test, not val
        browser = _chromium()
        if browser:
            dom, console = _open(browser, report[0])
            assert dom.count("<table class=\"methods\">") == 1 and console == [], console
        for damaged in ("{not json", json.dumps({"methods": {"model": {"headline": "test"}}})):
            path.write_text(damaged)
            result = CliRunner().invoke(app, ["report", str(out)])
            warnings = [line for line in result.output.splitlines() if line.startswith("warning:")]
            assert result.exit_code == 0 and len(warnings) == 1 and str(out / "3rscan" / REPORT) in warnings[0], \
                result.output
            assert "Traceback" not in result.output and _methods_html(report[0]) == []  # the report is still written
    finally:
        shutil.rmtree(path.parent)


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
