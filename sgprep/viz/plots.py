"""Plots of ``sgprep viz`` (matplotlib, ``pip install 'sgprep[viz]'``), returned as RGB arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.dataset as pds

from sgprep.store.layout import read_scan
from sgprep.viz import text
from sgprep.viz.pictures import caption, depth_picture, stack


def _figure(rows: int, cols: int, size):
    import matplotlib  # a missing one is the CLI's one-line 'pip install sgprep[viz]' (errors.missing_extra)

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt, *plt.subplots(rows, cols, figsize=size, dpi=80, squeeze=False)


def _pixels(plt, fig) -> np.ndarray:
    fig.tight_layout()
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image


def pose_qa_plot(out: Path, dataset: str, scan_id: str, threshold: float = 0.5) -> np.ndarray:
    """Per-frame depth agreement (rendered vs sensor depth within the tolerance) of one scan, the
    frames below ``threshold`` marked: a wrong pose shows as a dip."""
    rows = read_scan(out, dataset, "frames", scan_id).to_pylist()
    idx = np.array([r["frame_idx"] for r in rows])
    agree = np.array([np.nan if r["depth_agreement"] is None else r["depth_agreement"] for r in rows], float)
    plt, fig, ax = _figure(1, 1, (8, 3))
    ax = ax[0, 0]
    ax.plot(idx, agree, "-o", ms=3, color="#3070b0", label="depth agreement")
    low = agree < threshold
    ax.plot(idx[low], agree[low], "o", ms=7, color="#d03030", label=f"below {threshold}")
    ax.axhline(threshold, color="#d03030", lw=0.8, ls="--")
    ax.set(xlabel="frame", ylabel="agreement", ylim=(0, 1.02),
           title="share of pixels where rendered and sensor depth agree, per frame")
    ax.legend(loc="lower left", fontsize=8)
    return _pixels(plt, fig)


def stats_plot(out: Path, dataset: str) -> np.ndarray:
    """A dataset's histograms: node classes, visible objects per frame, object visibility, frames per scan."""
    folder = Path(out) / dataset
    plt, fig, axes = _figure(2, 2, (11, 7))
    fig.suptitle(f"{dataset}: statistics of the ground truth in {out}")
    if (folder / "nodes").is_dir():
        labels = pds.dataset(folder / "nodes", format="parquet").to_table(columns=["label"]).column("label").to_pylist()
        names, counts = np.unique(labels, return_counts=True)
        order = np.argsort(-counts)[:25]
        axes[0, 0].bar(names[order], counts[order], color="#3070b0")
        axes[0, 0].tick_params(axis="x", rotation=70, labelsize=7)
    axes[0, 0].set(title="classes (nodes)")
    frames = pds.dataset(folder / "frames", format="parquet").to_table(columns=["scan_id", "visible_objects"])
    axes[0, 1].hist(frames.column("visible_objects").to_numpy(), bins=20, color="#3070b0")
    axes[0, 1].set(title="visible objects per frame")
    vis = pds.dataset(folder / "frame_objects", format="parquet").to_table(columns=["visibility"]).column("visibility")
    axes[1, 0].hist(vis.to_numpy(zero_copy_only=False), bins=20, range=(0, 1), color="#3070b0")
    axes[1, 0].set(title="object visibility")
    _, per_scan = np.unique(frames.column("scan_id").to_numpy(zero_copy_only=False), return_counts=True)
    axes[1, 1].hist(per_scan, bins=20, color="#3070b0")
    axes[1, 1].set(title="frames per scan")
    return _pixels(plt, fig)


def pose_qa_picture(out: Path, dataset: str, scan, resolution, tolerance: float, threshold: float = 0.5) -> np.ndarray:
    """A scan's worst frame by depth agreement (rendered | sensor | error, :func:`depth_picture`) above
    its per-frame plot (:func:`pose_qa_plot`); the plot alone when no frame has pose QA."""
    plot = pose_qa_plot(out, dataset, scan.scan_id, threshold)
    rated = [f for f in read_scan(out, dataset, "frames", scan.scan_id).to_pylist() if f["depth_agreement"] is not None]
    if not rated:
        why = "its camera has no depth sensor" if scan.cameras()[1] is None else "no frame has sensor depth to compare with"
        return text.titled(plot, f"{caption(scan)}, pose QA: {why}")
    worst = min(rated, key=lambda f: (f["depth_agreement"], f["frame_idx"]))
    return text.titled(stack([depth_picture(scan, worst["frame_idx"], resolution, tolerance), plot]),
                       f"{caption(scan)}, pose QA: worst frame {worst['frame_idx']} (agreement "
                       f"{worst['depth_agreement']:.2f}) above every frame's agreement")


def training_plot(report: dict) -> np.ndarray:
    """``train-minimal``'s run (its report): the loss per epoch, and the held-out R@1 per epoch
    (``epoch_R@1``, :data:`sgprep.train.trainer.EPOCH_SCORE`) with its chance level where known."""
    plt, fig, axes = _figure(1, 2, (11, 3.6))
    epochs = np.arange(1, len(report["loss"]) + 1)
    axes[0, 0].plot(epochs, report["loss"], "o-", color="#3070b0", markersize=3)
    axes[0, 0].set(title="training loss (summed over the epoch's batches)", xlabel="epoch", ylabel="loss")
    scores = [np.nan if r is None else r for r in report.get("epoch_R@1", [])]
    if scores:
        axes[0, 1].plot(epochs[:len(scores)], scores, "o-", color="#c05020", markersize=3)
    axes[0, 1].set(title=f"held-out R@1 ({report.get('epoch_R@1_of', 'val')})", xlabel="epoch", ylabel="R@1",
                   ylim=(0, 1))
    return _pixels(plt, fig)
