"""`drivepose bench`: optimize, score every pose set with ground-truth-free metrics, rank, vote, select.

- `spec`: the benchmark file (YAML) and its resolved form `BenchSpec`;
- `runner`: `run_bench` (stages convert -> optimize -> metrics -> tables) and its jobs, run on an executor of
  `drivepose.parallel.executors`;
- `leaderboard`: ranks, means, improved-over-original counts, Markdown/CSV/rich renderers;
- `vote`: majority-vote selection and the `selected` pose set;
- `truth`: errors against ground truth and Spearman correlations;
- `plots`: PNG figures (matplotlib).
See docs/bench.md.
"""
