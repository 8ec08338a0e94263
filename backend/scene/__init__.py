"""Scene files: the one schema table of every key, loading and validation, and the checks
of a set-up that are made before any work.

    schema.py        every scene key: type, default, check, help (the one place for a key); reading, writing
    key_types.py     what the table's entries are: Field, Table, type tags, choices, per-value checks
    scene.py         ``Scene``: a TOML file loaded, validated and turned into cameras and grid
    setup_checks.py  warnings about a set-up: fields of view, microimages, depth of field
"""
