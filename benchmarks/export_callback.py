"""A Hydra callback that exports each job's evidence when the job ends (``hydra.callbacks``).

The sweep configs (``conf/sweep/``) enable it; a plain run or sweep can too::

    python train.py -m +sweep=reproduction           # on: into results/runs/<env>/<arm>/seed<k>
    python train.py -m env=rover_tower seed=0,1 hydra/callbacks=export_evidence

Each job's run is exported by :func:`benchmarks.export.export_run` into
``<out>/<its hydra.sweep.subdir>``, the name of its directory in a sweep (``<env>/<arm>/seed<k>``):
finished, with its binaries; stopped before its budget, as text marked partial. A job that was
skipped because it had finished exports again, changing nothing committed. An export that fails
is one warning line, and the sweep's other jobs go on (``python -m benchmarks.export`` redoes
it).
"""

from __future__ import annotations

import os
import sys
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

__all__ = ["ExportEvidence"]


class ExportEvidence(Callback):
    """Exports a job's run when the job ends.

    Args:
        out: where the evidence goes (relative: to the directory the sweep was started in).
        drop_replay: remove a finished run's replay chunks after its export
            (:func:`benchmarks.export.export_run`).
    """

    def __init__(self, out: str = "results/runs", drop_replay: bool = False) -> None:
        self.out = out
        self.drop_replay = drop_replay

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        from benchmarks.export import export_run

        hydra = config.hydra
        run_dir = hydra.runtime.output_dir
        # a sweep's job directory, and the name a sweep would give a plain run
        name = str(OmegaConf.select(config, "hydra.sweep.subdir"))
        out = os.path.join(hydra.runtime.cwd, self.out)
        try:
            dst = export_run(run_dir, os.path.join(out, name), name, self.drop_replay)
        except Exception as err:  # the evidence can be exported later; the sweep goes on
            first = str(err).splitlines()[0] if str(err) else repr(err)
            print(f"warning: {name}: evidence not exported: {first}", file=sys.stderr)
            return
        if dst is not None:
            print(f"{name}: evidence exported to {dst}", flush=True)
