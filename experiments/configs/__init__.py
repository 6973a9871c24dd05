"""Python config files (ml_collections ConfigDict); each defines get_config()."""
