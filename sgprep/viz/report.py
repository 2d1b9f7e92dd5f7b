"""``sgprep report OUT``: a static HTML report in ``OUT/report/`` that opens from the file system (no
server, no CDN, a few lines of inline JS):

* ``index.html`` — one table row per scan of every dataset: split, room, reference or rescan, frames
  projected and skipped, objects, failures (red) and warnings (amber), pose-QA outliers and a thumbnail;
  click a header to sort, type in the box (or open ``index.html#q=TEXT``) to filter rows. Below it,
  per dataset whose ``OUT/<dataset>/evaluation/methods.json`` exists (the last ``sgprep baseline`` or
  ``sgprep evaluate --with-baselines``, docs/baselines.md), the paper's Table 1 of its methods;
  what ``sgprep features`` computed (backbone, block, facet, dtype, frames and objects, the weights'
  sha256) and, after ``sgprep train-minimal``, a link to
* ``<dataset>/training.html`` — loss and held-out R@1 per epoch as a plot, the settings, the
  checkpoint and the test rows.
* ``<dataset>/<scan>/index.html`` — a page per projected scan: navigation (index, previous, next,
  its reference and rescans), its manifest report in sentences, a strip of frames with their patch
  labels, the most-seen non-structural objects, and its pictures as thumbnails that open the full
  picture on click.

Each page checks itself when it loads: it counts the images that failed to load and shows a red
banner if any did (``<body data-images=… data-broken=…>``, which the browser test reads).
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow.parquet as pq

from sgprep.baselines.run import REPORT
from sgprep.baselines.table import methods_table
from sgprep.datasets import open_dataset
from sgprep.store.layout import read_scan
from sgprep.store.manifest import MANIFEST, damaged_scans, own_folder, read_manifest
from sgprep.store.shards import write_text_atomic
from sgprep.viz import text
from sgprep.viz.pictures import fit_height, frame_picture, object_sheet, patch_tint, save_picture, seen_objects
from sgprep.viz.plans import changes_picture, graph_picture
from sgprep.viz.plots import pose_qa_picture, stats_plot, training_plot

STRIP = 8  # frames in a scan page's strip
SHEETS = 3  # object sheets on a scan page
THUMB_H = 200  # pixels, a picture's thumbnail
STYLE = ("body{font:14px system-ui,sans-serif;margin:24px;color:#222}img{border:1px solid #ccc}"
         "td,th{padding:3px 10px;text-align:left;vertical-align:middle}th{cursor:pointer;background:#eee}"
         "tr:nth-child(even){background:#f7f7f7}.bad{background:#c00;color:#fff;padding:2px 6px}"
         ".warn{background:#f0b400;color:#000;padding:2px 6px}"
         "nav{margin-bottom:12px}nav a{margin-right:14px}figure{display:inline-block;margin:6px}"
         "figcaption{font-size:12px;color:#555;max-width:420px}.strip img{margin-right:4px}")
CHECK = ("<script>window.addEventListener('load',()=>{const i=[...document.images];const b=i.filter(x=>!x.complete"
         "||x.naturalWidth===0);document.body.dataset.images=i.length;document.body.dataset.broken=b.length;if(b.length)"
         "{const d=document.createElement('p');d.className='bad';d.textContent=b.length+' image(s) failed to load';"
         "document.body.prepend(d);}});</script>")
# Sort by a header's column (numbers as numbers, a cell's data-v first), filter rows by their text.
TABLE_JS = ("<script>const T=document.getElementById('scans'),F=document.getElementById('filter');"
            "function filter(){const q=F.value.toLowerCase();for(const r of T.tBodies[0].rows)"
            "r.hidden=!r.textContent.toLowerCase().includes(q);}F.addEventListener('input',filter);"
            "const h=decodeURIComponent(location.hash);if(h.startsWith('#q=')){F.value=h.slice(3);filter();}"
            "T.querySelectorAll('th').forEach((th,i)=>th.addEventListener('click',()=>{const b=T.tBodies[0],"
            "d=th.dataset.d=th.dataset.d==='1'?'-1':'1',v=r=>r.cells[i].dataset.v??r.cells[i].textContent;"
            "[...b.rows].sort((x,y)=>{const a=v(x),c=v(y);return(isNaN(a)||isNaN(c)?a.localeCompare(c):a-c)*d})"
            ".forEach(r=>b.append(r));}));</script>")
COLUMNS = ("dataset", "split", "room", "scan", "role", "frames projected", "frames skipped", "objects",
           "failures and warnings", "pose-QA outliers", "thumbnail")


def _page(title: str, body: str, nav: str = "") -> str:
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style>{CHECK}</head><body>{nav}<h1>{html.escape(title)}</h1>{body}</body></html>\n")


def _e(value) -> str:
    return html.escape(str(value), quote=True)


def _cell(value, sort=None, bad: bool = False, warn: bool = False) -> str:
    """A table cell; ``bad`` (a failure) in red, ``warn`` (a warning on a healthy scan) in amber."""
    key = "" if sort is None else f" data-v='{_e(sort)}'"
    kind = "bad" if bad else "warn" if warn else ""
    return f"<td{key}>" + (f"<span class='{kind}'>{_e(value)}</span>" if kind and value else _e(value)) + "</td>"


def write_report(out: str | Path, threshold: float = 0.5,
                 on_progress: Callable[[int, int], None] | None = None,
                 damaged: dict[tuple[str, str], str] | None = None,
                 on_note: Callable[[str], None] | None = None) -> Path:
    """Write ``OUT/report/index.html`` and one page per projected scan; returns the index path.
    ``on_progress(done, total)`` is called once before the first scan and after each. A scan with a
    damaged shard (``damaged``, as :func:`sgprep.store.manifest.damaged_scans` gives it, computed when
    None) gets a row saying so instead of a page; a methods report that cannot be read is left out
    with one ``on_note`` line."""
    out = Path(out)
    manifest = read_manifest(out / MANIFEST)  # checked: no path it lists leaves OUT
    damaged = damaged_scans(out) if damaged is None else damaged
    folder = own_folder(out, out / "report")
    sections = {d: s for d, s in sorted(manifest["datasets"].items()) if "project" in s}
    total, done, rows, stats = sum(len(s["project"]["scans"]) for s in sections.values()), 0, [], []
    if on_progress:
        on_progress(0, total)
    for dataset, section in sections.items():
        cfg = section["project"]["config"]
        data = open_dataset(dataset, cfg["root"])
        bad = {s: why for (d, s), why in damaged.items() if d == dataset}  # reported, the rest goes on
        if bad:  # the statistics read every shard of the dataset
            stats.append(f"<p>{_e(dataset)} statistics left out: {len(bad)} scan(s) with a damaged shard</p>")
        elif not any(e["shards"] for e in section["project"]["scans"].values()):  # nothing to draw them from
            stats.append(f"<p>{_e(dataset)} statistics left out: every one of its {len(section['project']['scans'])} "
                         "scan(s) failed (their errors are in the table)</p>")
        else:
            save_picture(stats_plot(out, dataset), folder / dataset / "stats.png")
            stats.append(f"<a href='{dataset}/stats.png'><img src='{dataset}/stats.png' height='{THUMB_H}' "
                         f"alt='{dataset} statistics'></a>")
        split_of = {s: name for name, ids in section.get("splits", {}).items() for s in ids}
        scans = sorted(section["project"]["scans"].items())
        pages = [s for s, e in scans if not e["report"]["error"] and e["shards"] and s not in bad]
        shown = set(pages)
        for scan_id, entry in scans:
            if scan_id not in shown:
                report = entry["report"] if scan_id not in bad else \
                    {**entry["report"], "error": f"left out, {bad[scan_id]} (rerun its stage)"}
                rows.append(_failed_row(dataset, split_of.get(scan_id, ""), scan_id, report))
            else:
                rows.append(_scan_page(out, folder, dataset, data.scan(scan_id), entry, cfg, section, threshold,
                                       pages, split_of.get(scan_id, "")))
            done += 1
            if on_progress:
                on_progress(done, total)
    index = folder / "index.html"
    models = "".join(_training(out, folder, d, s) + _features_summary(out, d, s) for d, s in sections.items())
    body = _index_body(out, rows, stats, models + _methods(out, list(sections), on_note))
    write_text_atomic(index, _page("sgprep report", body))
    return index


def _index_body(out: Path, rows: list[str], stats: list[str], methods: str) -> str:
    head = "".join(f"<th>{_e(c)}</th>" for c in COLUMNS)
    return (f"<p>{len(rows)} scans in {_e(out.resolve())}. Click a column's header to sort by it; type to keep "
            "the rows that contain the text.</p><p><input id='filter' placeholder='filter, e.g. a room, val, "
            f"rescan' size='40'></p><table id='scans'><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}"
            f"</tbody></table>{TABLE_JS}{methods}<h2>statistics</h2>{''.join(stats)}")


def _methods(out: Path, datasets: list[str], on_note: Callable[[str], None] | None) -> str:
    """Each dataset's methods table (:func:`sgprep.baselines.table.methods_table`) from its
    ``OUT/<dataset>/evaluation/methods.json``; none without the file; a file that cannot be read as
    one is left out, with one note."""
    parts = []
    for dataset in datasets:
        path = out / dataset / REPORT
        if not path.is_file():
            continue
        try:
            header, rows, notes = methods_table(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:  # damaged or not one
            if on_note:
                on_note(f"{path} cannot be read as a methods report ({type(err).__name__}: {err}): rerun `sgprep "
                        "baseline` or `sgprep evaluate --with-baselines`; the report leaves its table out")
            continue
        head = "".join(f"<th>{_e(c)}</th>" for c in header)
        body = "".join("<tr>" + "".join(_cell(c) for c in row) + "</tr>" for row in rows)
        parts.append(f"<h2>{_e(dataset)}: methods (test split)</h2><p>Room retrieval R@1/R@3/R@5 in % among N "
                     f"scenes, retrieval ms per query and MB per scene, from {_e(path.relative_to(out))} "
                     f"(docs/baselines.md).</p><table class='methods'><thead><tr>{head}</tr></thead><tbody>{body}"
                     "</tbody></table>" + "".join(f"<p>{_e(n)}</p>" for n in notes))
    return "".join(parts)


def _training(out: Path, folder: Path, dataset: str, section: dict) -> str:
    """The training page ``report/<dataset>/training.html`` of the last ``train-minimal`` (the
    manifest's ``train`` stage): loss and held-out R@1 per epoch as a plot, the settings, the
    checkpoint, the test rows; returns its link for the index (nothing before a training)."""
    train = section.get("train", {})
    path = Path(train.get("report", {}).get("path", out / dataset / "train" / "report.json"))
    if not path.is_file():
        return ""
    report = json.loads(path.read_text())
    save_picture(training_plot(report), folder / dataset / "training.png")
    settings = "".join(f"<tr><td>{_e(k)}</td><td>{_e(v)}</td></tr>" for k, v in report["settings"].items())
    ckpt = train.get("checkpoint", {"path": str(path.with_suffix(".pt")), "sha256": "not recorded"})
    rows = [(sc, n, r) for sc, by_n in report["retrieval"].get(report["headline"], {}).items() for n, r in by_n.items()]
    results = "".join(f"<tr><td>{_e(sc)}</td><td>{_e(n)}</td><td>{r['queries']}</td>" + "".join(
        f"<td>{r[f'R@{k}']:.3f}</td><td>{r[f'chance_R@{k}']:.3f}</td>" for k in (1, 3, 5)) + "</tr>" for sc, n, r in rows)
    body = (f"<p>The last <code>sgprep train-minimal</code> into {_e(out.resolve())}: report {_e(path)}.</p>"
            f"<img src='training.png' alt='loss and held-out R@1 per epoch'><h2>settings</h2><table>{settings}</table>"
            f"<h2>checkpoint</h2><p>{_e(ckpt['path'])} (sha256 {_e(ckpt['sha256'])}; docs/data.md, report.pt)</p>"
            f"<h2>test split</h2><table><tr><th>scenario</th><th>N</th><th>queries</th><th>R@1</th><th>chance</th>"
            f"<th>R@3</th><th>chance</th><th>R@5</th><th>chance</th></tr>{results}</table>")
    write_text_atomic(folder / dataset / "training.html",
                      _page(f"{dataset}: training", body, "<nav><a href='../index.html'>all scans</a></nav>"))
    return (f"<h2>{_e(dataset)}: training</h2><p><a href='{dataset}/training.html'>the training page</a>: "
            f"{len(report['loss'])} epochs, modalities {_e(report['settings']['modalities'])}, final loss "
            f"{report['loss'][-1] if report['loss'] else '—'}.</p>")


def _features_summary(out: Path, dataset: str, section: dict) -> str:
    """What ``sgprep features`` wrote (the manifest's ``dinov2`` stage): backbone, block, facet,
    dtype, frames and objects covered, the weights' sha256 (from a shard's metadata)."""
    stage = section.get("dinov2")
    if not stage or not stage.get("scans"):
        return ""
    f, totals = stage["config"]["features"], stage.get("totals", {})
    done = [(s, e) for s, e in sorted(stage["scans"].items()) if e["shards"]]
    meta = {}
    if done:
        shard = out / done[0][1]["shards"]["patch_tokens"]["path"]
        meta = json.loads((pq.read_schema(shard).metadata or {}).get(b"sgprep", b"{}"))
    facts = [("backbone", stage.get("backbone", f.get("backbone"))), ("block", stage.get("block", f.get("block"))),
             ("facet", f.get("facet")), ("dtype", f.get("dtype")), ("scans", f"{len(done)} of {len(stage['scans'])}"),
             ("frames with patch tokens", totals.get("frames", 0)),
             ("objects with embeddings", totals.get("objects", 0)), ("weights", stage.get("weights")),
             ("weights sha256", meta.get("weights_sha256", "not recorded"))]
    rows = "".join(f"<tr><td>{_e(k)}</td><td>{_e(v)}</td></tr>" for k, v in facts)
    return f"<h2>{_e(dataset)}: features (<code>sgprep features</code>, docs/features.md)</h2><table>{rows}</table>"


def _failed_row(dataset: str, split: str, scan_id: str, report: dict) -> str:
    cells = [_cell(dataset), _cell(split), _cell(""), _cell(scan_id), _cell(""), _cell(report.get("projected", 0)),
             _cell(report.get("frames", 0) - report.get("projected", 0)), _cell(""),
             _cell(f"failed: {report['error']}", bad=True), _cell(""), _cell("")]
    return f"<tr>{''.join(cells)}</tr>"


def _role(scan) -> tuple[str, list]:
    """('reference' | 'rescan' | '', the other scans of its room as (scan id, what it is))."""
    ref = scan.reference()
    if ref is None:
        return "", []
    room = scan.dataset.rooms().get(ref.scan_id, [ref.scan_id])
    others = [(s, "reference" if s == ref.scan_id else "rescan") for s in room if s != scan.scan_id]
    return ("reference" if ref.scan_id == scan.scan_id else "rescan"), others


def _scan_page(out: Path, folder: Path, dataset: str, scan, entry: dict, cfg: dict, section: dict,
               threshold: float, pages: list[str], split: str) -> str:
    """Write one scan's page and its pictures under ``report/<dataset>/<scan>/``; returns its index row."""
    here = folder / dataset / scan.scan_id
    p, report = cfg["project"], entry["report"]
    frames = read_scan(out, dataset, "frames", scan.scan_id).to_pylist()
    low = [f["frame_idx"] for f in frames if f["depth_agreement"] is not None and f["depth_agreement"] < threshold]
    role, others = _role(scan)
    strip = _strip(out, dataset, scan, here, [f["frame_idx"] for f in frames], p["patch_grid"])
    seen = seen_objects(out, dataset, scan)
    body = [_facts(report, frames, low, threshold, role, others, pages), _features(section, scan.scan_id), strip,
            _objects_table(out, dataset, scan, seen)]
    body.append(_figures(here, _pictures(out, dataset, scan, frames, p, section, threshold, seen)))
    path = here / "index.html"
    write_text_atomic(path, _page(f"{dataset} scan {scan.scan_id}", "".join(body), _nav(scan.scan_id, pages)))
    skipped = report.get("frames", 0) - report.get("projected", 0)
    never = len(report.get("never_visible", []))
    warnings = ([f"frames skipped: {skipped}"] if skipped else []) + ([f"objects never visible: {never}"] if never else [])
    link = f"{dataset}/{scan.scan_id}/index.html"
    cells = [_cell(dataset), _cell(split), _cell(scan.room_id), f"<td><a href='{link}'>{_e(scan.scan_id)}</a></td>",
             _cell(role), _cell(report.get("projected", 0)), _cell(skipped, warn=skipped > 0),
             _cell(len(scan.objects())), _cell("; ".join(warnings), warn=True), _cell(len(low), warn=bool(low)),
             f"<td><a href='{link}'><img src='{dataset}/{scan.scan_id}/strip-0.jpg' height='48' alt='frame'></a></td>"]
    return f"<tr>{''.join(cells)}</tr>"


def _features(section: dict, scan_id: str) -> str:
    """What `sgprep features` wrote for the scan, as a sentence (nothing before it ran)."""
    entry = section.get("dinov2", {}).get("scans", {}).get(scan_id)
    if not entry:
        return ""
    return (f"<p>DINOv2 features: {entry['report']['frames']} frames with patch tokens, "
            f"{entry['report']['objects']} objects with embeddings.</p>")


def _nav(scan_id: str, pages: list[str]) -> str:
    k = pages.index(scan_id)
    prev = f"<a href='../{pages[k - 1]}/index.html'>&larr; previous scan</a>" if k else ""
    nxt = f"<a href='../{pages[k + 1]}/index.html'>next scan &rarr;</a>" if k + 1 < len(pages) else ""
    return f"<nav><a href='../../index.html'>all scans</a>{prev}{nxt}</nav>"


def _link(scan_id: str, pages: list[str]) -> str:
    return f"<a href='../{scan_id}/index.html'>{_e(scan_id)}</a>" if scan_id in pages else _e(scan_id)


def _facts(report: dict, frames: list[dict], low: list[int], threshold: float, role: str, others: list,
           pages: list[str]) -> str:
    """The manifest report and the scan's room, as sentences."""
    lines = [f"{report.get('projected', 0)} of {report.get('frames', 0)} frames projected."]
    for reason, idx in report.get("skipped", {}).items():
        lines.append(f"<span class='bad'>{len(idx)} frames {_e(reason)}</span>: {_e(text.spans(idx))}.")
    never = report.get("never_visible", [])
    lines.append(f"<span class='bad'>Never visible in any frame: objects {_e(', '.join(map(str, never)))}</span>."
                 if never else "Every object of the mesh is visible in some frame.")
    rated = sum(f["depth_agreement"] is not None for f in frames)
    lines.append(f"<span class='bad'>Pose QA: frames {_e(text.spans(low))} agree with the sensor depth on less than "
                 f"{threshold:.0%} of their pixels</span> (a wrong pose?)." if low else
                 f"Pose QA: all {rated} rated frames agree with the sensor depth on at least {threshold:.0%} of "
                 "their pixels.")
    if role:
        kin = ", ".join(f"{what} {_link(s, pages)}" for s, what in others) or "no other scan"
        lines.append(f"This scan is a {role}; its room holds {kin}.")
    return "<p>" + "<br>".join(lines) + "</p>"


def _strip(out: Path, dataset: str, scan, here: Path, projected: list[int], grid) -> str:
    """Up to :data:`STRIP` frames spread over the scan, tinted by patch label; each opens larger."""
    chosen = {projected[int(k)] for k in np.linspace(0, len(projected) - 1, min(STRIP, len(projected)))}
    images = []
    for n, frame in enumerate(f for f in scan.frames() if f.index in chosen):
        big = patch_tint(out, dataset, scan, frame, grid, 400)
        small = fit_height(big, 120)
        text.draw(big, f"frame {frame.index}", (6, 20), 0.6)
        text.draw(small, f"frame {frame.index}", (4, 14), 0.4)
        save_picture(big, here / f"frame-{n}.jpg")
        save_picture(small, here / f"strip-{n}.jpg")
        images.append(f"<a href='frame-{n}.jpg'><img src='strip-{n}.jpg' alt='frame {frame.index}'></a>")
    return ("<h2>frames</h2><p>Each patch tinted by its label's object colour (the frame picture below explains "
            f"the colours).</p><div class='strip'>{''.join(images)}</div>")


def _objects_table(out: Path, dataset: str, scan, seen: list[int]) -> str:
    """The most-seen non-structural objects: id, class, top views, best visibility."""
    views = {r["object_id"]: r["views"] for r in read_scan(out, dataset, "object_views", scan.scan_id).to_pylist()}
    objects, rows = scan.objects(), []
    for i in seen[:10]:
        rated = [v["visibility"] for v in views[i] if v["visibility"] is not None]  # None: too small to rate
        rows.append(f"<tr><td>{i}</td><td>{_e(objects[i].label if i in objects else '?')}</td><td>{len(views[i])}</td>"
                    f"<td>{f'{max(rated):.2f}' if rated else 'not rated'}</td></tr>")
    rows = "".join(rows)
    return ("<h2>most-seen objects</h2><table><thead><tr><th>id</th><th>class</th><th>top views</th>"
            f"<th>best visibility</th></tr></thead><tbody>{rows}</tbody></table>")


def _pictures(out: Path, dataset: str, scan, frames: list[dict], p: dict, section: dict, threshold: float,
              seen: list[int]) -> list[tuple[str, str, np.ndarray]]:
    """(file name, caption, picture) of a scan page."""
    first = frames[0]["frame_idx"]
    found = [("frame.jpg", f"frame {first}: objects per pixel, patch labels and coverage",
              frame_picture(out, dataset, scan, first, p["resolution"], p["patch_grid"]))]
    found += [(f"object-{i}.jpg", f"object {i}: its top views and crops",
               object_sheet(out, dataset, scan, i, p["resolution"])) for i in seen[:SHEETS]]
    if "graphs" in section and scan.scan_id in section["graphs"].get("scans", {}):
        found.append(("graph.png", "scene graph from above", graph_picture(out, dataset, scan)))
        change = changes_picture(out, dataset, scan)
        if change is not None:
            found.append(("changes.png", "changes against the reference", change))
    found.append(("pose-qa.jpg", "pose QA: the worst frame (rendered | sensor | error) and every frame's agreement",
                  pose_qa_picture(out, dataset, scan, p["resolution"], p["depth_tolerance_m"], threshold)))
    return found


def _figures(here: Path, pictures: list[tuple[str, str, np.ndarray]]) -> str:
    """Save each picture and a thumbnail of it; the thumbnails, each opening its picture."""
    body = []
    for name, title, image in pictures:
        save_picture(image, here / name)
        thumb = f"thumb-{Path(name).stem}.jpg"
        save_picture(fit_height(image, min(THUMB_H, image.shape[0])), here / thumb)
        body.append(f"<figure><a href='{name}'><img src='{thumb}' alt='{_e(title)}'></a>"
                    f"<figcaption>{_e(title)}</figcaption></figure>")
    return "<h2>pictures</h2><p>Click a picture to open it in full.</p>" + "".join(body)
