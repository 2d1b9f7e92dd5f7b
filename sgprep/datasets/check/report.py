"""What ``sgprep check`` reports: findings that name the file, the problem and the fix, collected so
that one bad file never hides the rest. A dataset is clean when there are no findings.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Callable


from sgprep.errors import DataError


@dataclass(frozen=True)
class Finding:
    """One problem: which ``check`` found it, the file, what is wrong and how to fix it."""

    check: str
    path: str
    problem: str
    fix: str = ""

    def __str__(self) -> str:
        return f"[{self.check}] {self.path}: {self.problem}" + (f". {self.fix}" if self.fix else "")


@dataclass
class Report:
    dataset: str
    root: str
    scans: int = 0
    findings: list[Finding] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.findings

    def counts(self) -> dict[str, int]:
        return dict(sorted(Counter(f.check for f in self.findings).items()))

    def to_json(self) -> str:
        return json.dumps({"dataset": self.dataset, "root": self.root, "scans": self.scans, "ok": self.ok,
                           "counts": self.counts(), "findings": [asdict(f) for f in self.findings]}, indent=1)


def frames_text(indices: list[int]) -> str:
    head = ", ".join(map(str, indices[:8]))
    return head + (f" … ({len(indices)} in all)" if len(indices) > 8 else "")


class Collector:
    """Runs check steps, turning a raised DataError into a finding so one bad file never hides the rest."""

    def __init__(self, report: Report):
        self.report = report

    def add(self, check: str, path, problem: str, fix: str = "") -> None:
        # a missing file is met by several checks: say it once
        if all((f.path, f.problem) != (str(path), problem) for f in self.report.findings):
            self.report.findings.append(Finding(check, str(path), problem, fix))

    def run(self, check: str, step: Callable[[], object]):
        try:
            return step()
        except DataError as err:
            kind = "truncated" if "truncated" in err.problem or "not a readable zip" in err.problem else (
                "missing-file" if err.problem.startswith("is missing") else check)
            self.add(kind, err.path, err.problem, err.fix)
            return None
