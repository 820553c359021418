"""Face templates: the default head, ARKit blendshapes, users' avatars and basis fitting."""
