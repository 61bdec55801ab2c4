"""``python -m pipeline <stage> ...``: one entry point for every stage.

Stages: synth, vision, estimation, identification, report, gap, calibrate, sweep,
paper, bench, check (the preflight of a run), status (which trials failed, and
where); plus ``roles DIR`` (prints the identification trial ids of a folder, used by the
Makefile to know which states the fit depends on).
"""

from __future__ import annotations

import importlib
import sys

STAGES = {
    "synth": "pipeline.synth.cli",
    "vision": "pipeline.vision.cli",
    "estimation": "pipeline.estimation.cli",
    "identification": "pipeline.identification.cli",
    "report": "pipeline.report.cli",
    "gap": "pipeline.gap.cli",
    "calibrate": "pipeline.calibrate",
    "sweep": "pipeline.model.sweep",
    "paper": "pipeline.model.paper",
    "check": "pipeline.preflight",
    "status": "pipeline.status",
}


def roles(argv: list[str]) -> int:
    """Print the identification trial ids of a video folder (sidecar role or default)."""
    from pipeline.contract import default_role, list_trials, load_sidecar
    from pipeline.io import PipelineError

    if len(argv) != 1:
        print("usage: python -m pipeline roles VIDEO_DIR", file=sys.stderr)
        return 2
    ids = []
    for trial in list_trials(argv[0]):
        if trial.sidecar_path is None:
            continue
        try:
            if default_role(load_sidecar(trial.sidecar_path)) == "identification":
                ids.append(trial.trial_id)
        except PipelineError:
            continue
    print(" ".join(ids))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        print("usage: python -m pipeline {" + ",".join([*STAGES, "roles"]) + "} [--help] ...")
        return 0 if argv else 2
    stage, rest = argv[0], argv[1:]
    if stage == "roles":
        return roles(rest)
    if stage not in STAGES:
        print(f"error: unknown stage {stage!r}; choose from {', '.join(STAGES)}, roles",
              file=sys.stderr)
        return 2
    module = importlib.import_module(STAGES[stage])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
