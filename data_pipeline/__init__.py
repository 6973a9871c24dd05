"""Data: synthetic world, clip format, token store, training sequences, grain loaders."""
