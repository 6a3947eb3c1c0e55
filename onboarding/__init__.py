"""clon.onboarding: CAD meshes -> 42 RGB-D templates, linguistic memory, object-set cue statistics (offline)."""
