"""The learner: KOIDDPG, its presets, its proposals, its replay buffers, networks and diagnostics."""
