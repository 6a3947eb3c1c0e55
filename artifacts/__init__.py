"""clon.artifacts: torch-free on-disk formats (onboarded object set, bundle, BOP files)."""
