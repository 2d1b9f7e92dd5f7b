"""``sgprep report OUT``: a static HTML report in ``OUT/report/`` that opens from the file system (no
server, no CDN): an index of datasets and scans, and a page per scan with its pictures and its
manifest report (skipped frames, never-visible objects, pose-QA outliers).

Each page checks itself when it loads: it counts the images that failed to load and shows a red
banner if any did (``<body data-images=… data-broken=…>``, which the browser test reads).
"""

from __future__ import annotations

import html
import json
from pathlib import Path

from sgprep.datasets import open_dataset
from sgprep.store.layout import read_scan
from sgprep.viz.pictures import changes_picture, frame_picture, graph_picture, most_seen, object_sheet, save_png
from sgprep.viz.plots import pose_qa_picture, stats_plot

STYLE = ("body{font:14px system-ui,sans-serif;margin:24px;color:#222}img{max-width:100%;border:1px solid #ccc;"
         "margin:6px 0}td,th{padding:2px 10px;text-align:left}.bad{background:#c00;color:#fff;padding:8px}")
CHECK = ("<script>window.addEventListener('load',()=>{const i=[...document.images];const b=i.filter(x=>!x.complete"
         "||x.naturalWidth===0);document.body.dataset.images=i.length;document.body.dataset.broken=b.length;if(b.length)"
         "{const d=document.createElement('p');d.className='bad';d.textContent=b.length+' image(s) failed to load';"
         "document.body.prepend(d);}});</script>")


def _page(title: str, body: str) -> str:
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style>{CHECK}</head><body><h1>{html.escape(title)}</h1>{body}</body></html>\n")


def write_report(out: str | Path, threshold: float = 0.5) -> Path:
    """Write ``OUT/report/index.html`` and one page per projected scan; returns the index path."""
    out = Path(out)
    manifest = json.loads((out / "manifest.json").read_text())
    folder = out / "report"
    items = []
    for dataset, section in sorted(manifest["datasets"].items()):
        if "project" not in section:
            continue
        cfg = section["project"]["config"]
        data = open_dataset(dataset, cfg["root"])
        save_png(stats_plot(out, dataset), folder / dataset / "stats.png")
        links = []
        for scan_id, entry in sorted(section["project"]["scans"].items()):
            if entry["report"]["error"] or not entry["shards"]:
                continue
            page = _scan_page(out, folder, dataset, data.scan(scan_id), entry, cfg, section, threshold)
            links.append(f"<li><a href='{page.relative_to(folder)}'>{scan_id}</a></li>")
        items.append(f"<h2>{dataset}</h2><img src='{dataset}/stats.png' alt='statistics'><ul>{''.join(links)}</ul>")
    index = folder / "index.html"
    index.write_text(_page("sgprep report", "".join(items)))
    return index


def _scan_page(out: Path, folder: Path, dataset: str, scan, entry: dict, cfg: dict, section: dict,
               threshold: float) -> Path:
    """One scan's page and its pictures under ``report/<dataset>/<scan>/``."""
    here = folder / dataset / scan.scan_id
    p = cfg["project"]
    frames = read_scan(out, dataset, "frames", scan.scan_id).to_pylist()
    pictures = [("frame", frame_picture(out, dataset, scan, frames[0]["frame_idx"], p["resolution"], p["patch_grid"]))]
    best = most_seen(out, dataset, scan.scan_id)
    if best is not None:
        pictures.append((f"object {best}: top views", object_sheet(out, dataset, scan, best, p["resolution"])))
    if "graphs" in section and scan.scan_id in section["graphs"].get("scans", {}):
        pictures.append(("scene graph (top-down)", graph_picture(out, dataset, scan)))
        change = changes_picture(out, dataset, scan)
        if change is not None:
            pictures.append(("changes against the reference", change))
    pictures.append(("pose QA (worst frame: rendered | sensor | error)",
                     pose_qa_picture(out, dataset, scan, p["resolution"], p["depth_tolerance_m"], threshold)))
    body = []
    for n, (title, image) in enumerate(pictures):
        save_png(image, here / f"{n}.png")
        body.append(f"<h3>{html.escape(title)}</h3><img src='{n}.png' alt='{html.escape(title)}'>")
    report = entry["report"]
    low = [f["frame_idx"] for f in frames if f["depth_agreement"] is not None and f["depth_agreement"] < threshold]
    facts = {"frames projected": report.get("projected"), "frames skipped": report.get("skipped"),
             "objects never visible": report.get("never_visible"), f"pose-QA agreement < {threshold}": low}
    features = section.get("dinov2", {}).get("scans", {}).get(scan.scan_id)  # `sgprep features`
    if features:
        facts |= {"frames with tokens": features["report"]["frames"],
                  "objects with embeddings": features["report"]["objects"]}
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(json.dumps(v))}</td></tr>" for k, v in facts.items())
    path = here / "index.html"
    path.write_text(_page(f"{dataset} scan {scan.scan_id}", f"<table>{rows}</table>{''.join(body)}"
                          "<p><a href='../../index.html'>all scans</a></p>"))
    return path
