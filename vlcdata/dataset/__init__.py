"""A finished dataset directory: its manifest, its card, its summary, and validating it against the manifest."""
