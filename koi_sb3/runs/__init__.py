"""Runs: the config, the `koi-sb3 train` pipeline, run directories, evaluations, sweeps, summaries and plots."""
