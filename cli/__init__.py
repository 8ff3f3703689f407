"""The `koi-sb3` command line (installed as the package ``koi_sb3_cli``)."""
