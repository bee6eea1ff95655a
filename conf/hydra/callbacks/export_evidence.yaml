# Each job's evidence exported when the job ends (benchmarks/export.py): into
# <out>/<env>/<arm>/seed<k>, finished runs with their final model and one compact snapshot.
# On in the sweep configs (conf/sweep/); elsewhere: hydra/callbacks=export_evidence.
export_evidence:
  _target_: benchmarks.export.ExportEvidence
  # relative to the directory the sweep is started in
  out: results/runs
  # remove a finished run's replay chunks (GBs at the paper's buffer) after its export
  drop_replay: false
