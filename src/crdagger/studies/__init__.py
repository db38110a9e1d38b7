"""Studies: DAgger rounds, the one-command pipeline and ablation sweeps (variants x seeds)."""
