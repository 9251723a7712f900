"""The scene plug-ins: the shipped scene files (`*.toml` in this folder, volumes in `data/`) and the
procedural volume generators. Adding a scene is dropping a TOML file here; adding a generator is one
function in `generators.py` and one entry in its `GENERATORS`. The framework reaches both through
`cloudbench.plugins`."""
