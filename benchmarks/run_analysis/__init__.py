"""The analysis of train.py runs behind RESULTS.md: tables, figures and the paper's claims.

Used by ``python -m benchmarks.reproduce analyse`` (and its tests); it reads run directories only
(``metrics.csv``, ``config.yaml``, attention snapshots or their committed statistics), so it
rebuilds every figure and table from committed evidence alone. One module per job:
:mod:`.runs` (finding and reading runs, naming arms), :mod:`.tables`, :mod:`.claims`,
:mod:`.figures`, :mod:`.report` (all of them into one folder).

:func:`analyse` groups the runs it finds by (environment, normalizer, γ) and writes the figures
(PNG) and the results table (Markdown + JSON):

* ``fig2_attention_distribution_<env>.png``: distribution of agent 0's attention weights over
  training, per normalizer (the paper's Fig. 2);
* ``fig3_return_<env>.png``: mean evaluation return vs episodes, mean ± std over seeds (Fig. 3);
* ``fig4_heatmaps_<env>.png``: per-head attention of every agent at the end of training next to
  the ground truth (Fig. 4, Rover-Tower and Grouped CTC);
* ``attention_on_ground_truth_<env>.png``: attention mass on the relevant agents vs episodes;
* ``zero_share_over_training_<env>.png``: share of exact-zero attention weights vs episodes;
* ``gamma_over_training_<env>.png``: γ per head vs episodes, where it is scheduled or learned;
* ``learned_gamma.md`` / ``.json``: every such run's γ per head at the end and halfway;
* ``gap_vs_agents.md`` / ``.json`` and ``gap_vs_agents_<env>.png``: where one environment ran
  at several team sizes (e.g. Rover-Tower's ``n_pairs``), each arm's greedy return at the
  budget all sizes share, its gap to softmax (Welch p), exact zeros and mass on the ground
  truth against the number of agents;
* ``results.md`` / ``results.json``: final return (mean ± std over seeds; the headline is the
  final models' fresh-state evaluation, ``python -m benchmarks.fresh_eval``, read from
  ``results/fresh_eval`` where every finished run of an environment has one, with the
  in-training figure, the last 3 evaluations, beside it), episodes until a seed covers 80% of
  the way from its first evaluation to the best arm's final in-training return, fraction of
  exact-zero weights, attention mass on ground truth;
* ``maac_reference.md`` / ``.json`` (Rover-Tower): each arm's final returns beside the ~125
  per episode MAAC's author reports after 50,000 episodes;
* ``fidelity.md`` / ``.json`` (Rover-Tower): our softmax training return in 120-episode windows
  over the first 1,200 episodes beside the original MAAC code's;
* ``claims.md`` / ``claims.json``: each of the paper's claims (:data:`.claims.CLAIMS`) per
  environment and arm, Welch's test in the claim's direction, its verdict and the seeds that
  would decide it;
* ``adaptive_vs_fixed_gamma.md`` / ``.json``: each scheduled or learned γ against softmax and
  each fixed γ (final return, area under the curve, exact zeros, attention on ground truth).
"""

from .report import analyse

__all__ = ["analyse"]
