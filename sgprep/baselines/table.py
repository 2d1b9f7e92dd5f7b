"""The paper's Table 1 as plain cells, from a report with ``methods`` (``sgprep baseline``, ``sgprep
evaluate --with-baselines``): one row per method, per candidate count the static and the temporal
R@1/3/5 (in %, as the paper) and the retrieval time per query, then the storage per scene. The CLI
prints it with rich and ``sgprep report`` writes it as HTML; both take these cells, so they agree.
Headline split (test) only; the other splits are in the JSON.
"""

from __future__ import annotations

from sgprep.baselines.run import METHODS

SIZES = ("N10", "N50", "all")
SCENARIOS = ("static", "temporal")
MISSING = "—"  # a row the protocol does not give (the paper's "--")


def method_order(methods: dict) -> list[str]:
    """The evaluated model(s) first, in name order, then the baselines in :data:`METHODS` order
    (a report written as sorted JSON loses the order it was made in)."""
    return sorted(methods, key=lambda m: (m in METHODS, METHODS.index(m) if m in METHODS else 0, m))


def _recall(row: dict | None, prefix: str = "") -> str:
    """'R@1/R@3/R@5' in % with one decimal, or :data:`MISSING`."""
    return MISSING if row is None else "/".join(f"{100 * row[f'{prefix}R@{k}']:.1f}" for k in (1, 3, 5))


def _row(report: dict, scenario: str, size: str) -> dict | None:
    return report["retrieval"].get(report["headline"], {}).get(scenario, {}).get(size)


def _scenes(methods: dict, size: str) -> str:
    """'N10' → '10'; 'all' → 'all n' or 'all n–m' (the scene counts over every method's rows)."""
    if size != "all":
        return size[1:]
    rows = [r for m in methods.values() for sc in SCENARIOS if (r := _row(m, sc, size))]
    if not rows:
        return "all"
    low, high = min(r["candidates_min"] for r in rows), max(r["candidates_max"] for r in rows)
    return f"all {low}" if low == high else f"all {low}–{high}"


#: Marks a cell that is sgprep's own, not a number the paper has (a baseline's static rows)
OWN = "*"


def methods_table(report: dict, sizes: tuple[str, ...] = SIZES) -> tuple[list[str], list[list[str]], list[str]]:
    """(header, rows, notes) of ``report["methods"]`` (each method in ``sgprep evaluate``'s layout),
    for the candidate counts ``sizes`` (all of :data:`SIZES`, or one per table: the terminal prints
    one table per N so that it fits 100 columns).

    The header names per candidate count (``10``, ``50``, ``all 13``) ``<N> static`` and ``<N>
    temporal`` (cells 'R@1/R@3/R@5' in %) and ``<N> ms/query``, then ``MB/scene``. The last row is
    chance, cell by cell from the first method (in :func:`method_order`) that has that row: the
    methods share candidate sets. A baseline's static cell is sgprep's own (the paper has no static
    rows for them): it ends in :data:`OWN`, and a note says why. Notes: what :data:`OWN` marks, why a
    method has no static rows, and how many static targets the exclusion window left without a frame."""
    methods = report["methods"]
    order = method_order(methods)
    header = ["method"]
    for size in sizes:
        scenes = _scenes(methods, size)
        header += [f"{scenes} static", f"{scenes} temporal", f"{scenes} ms/query"]
    header.append("MB/scene")
    rows, chance, own = [], ["chance"], []
    for name in order:
        m, cells = methods[name], [name]
        for size in sizes:
            for sc in SCENARIOS:
                cell = _recall(_row(m, sc, size))
                if sc == "static" and name in METHODS and cell != MISSING:
                    cell += " " + OWN
                    own += [name] if name not in own else []
                cells.append(cell)
            ms = m["retrieval_ms_per_query"].get(size)
            cells.append(MISSING if ms is None else f"{ms:.2f}")
        rows.append(cells + [f"{m['storage_mb_per_scene']:.3f}"])
    for size in sizes:
        for sc in SCENARIOS:
            first = next((r for name in order if (r := _row(methods[name], sc, size))), None)
            chance.append(_recall(first, "chance_"))
        chance.append("")
    rows.append(chance + [""])
    window = report.get("settings", {}).get("exclude_window")
    notes = [f"{OWN} {name} static: sgprep's own row, not in the paper (a query's own scan is its map, frames "
             f"within ±{window} of it excluded; docs/baselines.md)" for name in own]
    why: dict[str, list[str]] = {}
    for name in order:
        if "static_omitted" in methods[name]:
            why.setdefault(methods[name]["static_omitted"], []).append(name)
    notes += [f"no static rows for {', '.join(names)}: {reason}" for reason, names in why.items()]
    for name in order:  # a static target with no frame to match ranks last: say so, or 0 reads as a result
        if blind := methods[name].get("static_no_frame_outside_window"):
            notes.append(f"{name}: {blind[0]} of {blind[1]} held-out queries (val and test) have no frame of their own scan outside the "
                         f"±{blind[2]} exclusion window, so their static target cannot rank first: lower "
                         "--exclude-window below the scans' frame counts")
    return header, rows, notes
