"""What ``sgprep check`` reports: findings that name the file, the problem and the fix, collected so
that one bad file never hides the rest. A dataset is clean when there are no findings.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Callable


from sgprep.errors import DataError, MissingFileError
from sgprep.geometry.transforms import rigid_problem
from sgprep.io.files import os_problem


#: error: the data is unusable as is. warning: a known quirk that the stages handle (e.g. ScanNet's
#: invalid-pose frames, which every real ScanNet scan has).
SEVERITIES = ("error", "warning")


@dataclass(frozen=True)
class Finding:
    """One problem: which ``check`` found it, the file, what is wrong, how to fix it, and how bad it is."""

    check: str
    path: str
    problem: str
    fix: str = ""
    severity: str = "error"

    def __str__(self) -> str:
        return f"{self.severity} [{self.check}] {self.path}: {self.problem}" + (f". {self.fix}" if self.fix else "")


@dataclass
class Report:
    dataset: str
    root: str
    scans: int = 0
    findings: list[Finding] = field(default_factory=list)

    frames: int = 0

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "error"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "warning"]

    @property
    def ok(self) -> bool:
        """No errors (warnings are quirks the stages handle)."""
        return not self.errors

    def exit_code(self, strict: bool = False) -> int:
        """0 clean or warnings only, 1 errors (or, ``strict``, warnings)."""
        return 1 if self.errors or (strict and self.warnings) else 0

    def counts(self) -> dict[str, int]:
        return dict(sorted(Counter(f.check for f in self.findings).items()))

    def to_json(self) -> str:
        return json.dumps({"dataset": self.dataset, "root": self.root, "scans": self.scans, "frames": self.frames,
                           "ok": self.ok, "errors": len(self.errors), "warnings": len(self.warnings),
                           "counts": self.counts(), "findings": [asdict(f) for f in self.findings]}, indent=1)


def frames_text(indices: list[int]) -> str:
    head = ", ".join(map(str, indices[:8]))
    return head + (f" … ({len(indices)} in all)" if len(indices) > 8 else "")


class Collector:
    """Runs check steps, turning a raised DataError into a finding so one bad file never hides the rest."""

    def __init__(self, report: Report):
        self.report = report
        self._said: set[tuple[str, str]] = set()  # (path, problem) of every finding: O(1) de-duplication

    def add(self, check: str, path, problem: str, fix: str = "", severity: str = "error") -> None:
        # a missing file is met by several checks: say it once
        key = (str(path), problem)
        if key not in self._said:
            self._said.add(key)
            self.report.findings.append(Finding(check, str(path), problem, fix, severity))

    def warn(self, check: str, path, problem: str, fix: str = "") -> None:
        self.add(check, path, problem, fix, "warning")

    def each_scan(self, ds, kind: str, check: Callable[[object], None], on_scan: Callable[[str], None] | None) -> None:
        """``check(scan)`` for every scan of ``ds``, counted; a scan that cannot be opened is one ``kind``
        finding and the others go on; ``on_scan(scan_id)`` after each."""
        for scan_id in ds.scan_ids():
            self.report.scans += 1
            scan = self.run(kind, ds.scan, scan_id)
            if scan is not None:
                check(scan)
            if on_scan:
                on_scan(scan_id)

    def run(self, check: str, step: Callable[..., object], *args):
        """``step(*args)``, or None after recording its DataError (and any other exception, as a bug)."""
        try:
            return step(*args)
        except DataError as err:
            kind = "truncated" if "truncated" in err.problem or "not a readable zip" in err.problem else (
                "missing-file" if isinstance(err, MissingFileError) or err.problem.startswith("is missing") else check)
            self.add(kind, err.path, err.problem, err.fix)
        except OSError as err:  # an unreadable file or folder: the file's fault, not a bug
            problem = os_problem(self.report.root, err)
            self.add("unreadable", problem.path, problem.problem, problem.fix)
        except Exception as err:  # noqa: BLE001 - malformed data must be a finding, never a traceback
            self.add(check, self.report.root, f"internal error {type(err).__name__}: {err}",
                     "a bug in sgprep: please report it")
        return None


def check_frames(scan, c: Collector, quick: bool = False, on_frame: Callable[[], None] | None = None) -> int:
    """Read and decode every frame of ``scan`` (``quick``: the first and the last): each unreadable
    pose, colour or depth file is an error naming it; unusable poses are one warning (the stages
    skip those frames). Returns the frames decoded."""
    color_cam, depth_cam = scan.cameras()
    frames = list(scan.frames())
    if quick and frames:
        frames = list({f.index: f for f in (frames[0], frames[-1])}.values())
    invalid = []
    for frame in frames:
        if frame.pose_fault:
            c.run("pose", lambda: scan.pose(frame.index))
        elif frame.pose_problem:
            invalid.append((frame, rigid_problem(frame.pose)))
        for kind, read, camera in (("colour", frame.color, color_cam), ("depth", frame.depth, depth_cam)):
            if camera is None:  # no depth sensor
                continue
            image = _decode(frame, kind, read, camera, c)
            if image is not None and image.shape[:2] != (camera.height, camera.width):
                c.add("frames", frame.source.where(frame.index, kind), f"{kind} image is {image.shape[1]}×"
                      f"{image.shape[0]}, the camera is {camera.width}×{camera.height}", "re-download the scan")
        if on_frame:
            on_frame()
    if invalid:
        kinds = "; ".join(sorted({problem for _, problem in invalid}))
        c.warn("pose", invalid[0][0].source.where(invalid[0][0].index, "pose"), f"frame(s) "
               f"{frames_text([f.index for f, _ in invalid])} have unusable poses ({kinds})", "the stages skip these frames")
    return len(frames)

def _decode(frame, kind: str, read, camera, c: Collector):
    """A frame's colour or depth image decoded, or None after recording why not. A colour image whose
    header states another size than the camera's is a finding without being decoded: a header
    claiming 65535×65535 pixels must not allocate them."""
    if kind == "colour":
        shape = c.run("frames", frame.source.color_size, frame.index)
        if shape is None:
            return None
        if shape != (camera.height, camera.width):
            c.add("frames", frame.source.where(frame.index, kind), f"{kind} image is {shape[1]}×{shape[0]}, the "
                  f"camera is {camera.width}×{camera.height}", "re-download the scan")
            return None
    return c.run("frames", read)
