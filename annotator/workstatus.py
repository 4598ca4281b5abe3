"""`annotate status`: what the work folder holds per episode and stage (done, stale, failed, pending).

Reads only the work folder's own files: completion markers, ``W/status/*.failed.json`` and the saved
pipeline; a stage's marker is compared with the hashes the stage would record now
(``stages.runner.stage_hashes``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from annotator.errors import AnnotatorError
from annotator.workdir import FAILED_SUFFIX, STAGES, Workdir, read_json


@dataclass(frozen=True)
class StatusReport:
    work: Path
    # episode -> stage -> "done" | "stale" | "failed" | "pending"
    table: dict[str, dict[str, str]]
    failures: dict[tuple[str, str], str]

    def counts(self) -> dict[str, dict[str, int]]:
        """stage -> {"done": n, "stale": n, "failed": n, "pending": n}."""
        out = {s: {"done": 0, "stale": 0, "failed": 0, "pending": 0} for s in STAGES}
        for row in self.table.values():
            for s in STAGES:
                out[s][row.get(s, "pending")] += 1
        return out

    def render(self) -> str:
        lines = [f"work folder {self.work}: {len(self.table)} episodes"]
        width = max([len("episode"), *(len(e) for e in self.table)])
        lines.append(f"  {'episode':{width}s}  " + " ".join(f"{s:8s}" for s in STAGES))
        for ep, row in sorted(self.table.items()):
            lines.append(f"  {ep:{width}s}  " + " ".join(f"{row.get(s, 'pending'):8s}" for s in STAGES))
        for s, c in self.counts().items():
            lines.append(f"  {s:7s} " + "  ".join(f"{k} {v}" for k, v in c.items()))
        for (ep, stage), reason in sorted(self.failures.items()):
            lines.append(
                f"  FAILED {ep} [{stage}]: {reason} (log: {self.work / 'logs' / f'{ep}.{stage}.log'})"
            )
        return "\n".join(lines)


def _episode_names(work: Workdir) -> Iterable[str]:
    names = set()
    if work.episodes_dir.is_dir():
        names |= {p.name for p in work.episodes_dir.iterdir() if p.is_dir() and not p.name.startswith(".")}
    if work.status_dir.is_dir():
        names |= {p.name.rsplit(".", 3)[0] for p in work.status_dir.glob(f"*{FAILED_SUFFIX}")}
    return sorted(names)


def status_report(work_root: Path) -> StatusReport:
    """What is done, stale (done with another config or input), failed or pending, per episode."""
    from annotator.stages.ingest import CONFIG_SECTIONS as INGEST_SECTIONS
    from annotator.stages.runner import EPISODE_STAGES, stage_hashes

    work = Workdir(work_root)
    cfg = work.load_pipeline()
    table: dict[str, dict[str, str]] = {}
    failures: dict[tuple[str, str], str] = {}
    for ep in _episode_names(work):
        row: dict[str, str] = {}
        for stage in STAGES:
            failed = work.failed_path(ep, stage)
            rec = work.done_record(ep, stage)
            if failed.is_file():
                row[stage] = "failed"
                failures[(ep, stage)] = str(read_json(failed).get("reason", "?"))
            elif rec is None:
                row[stage] = "pending"
            elif stage in EPISODE_STAGES:
                try:
                    ch, ih = stage_hashes(stage, ep, cfg, work)
                    row[stage] = "done" if work.is_current(ep, stage, ch, ih) else "stale"
                except AnnotatorError:
                    row[stage] = "stale"
            else:  # ingest: the log is not at hand here; the config part of its marker is checked
                current = rec.get("config_hash") == cfg.section_hash(*INGEST_SECTIONS)
                row[stage] = "done" if current else "stale"
        table[ep] = row
    return StatusReport(Path(work_root), table, failures)
