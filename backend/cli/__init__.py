"""The ``flame-tomography`` command line: a thin layer over the backend, one module per verb
(each with ``add_parser`` and its command); ``main.main`` is the entry point.

    main.py                 the parser, the one-line errors and exit statuses, the small verbs
    args.py                 argparse types that refuse a bad value with one line
    reconstruct.py          ``reconstruct``
    reconstruct_sequence.py ``reconstruct-sequence``
    design.py               ``design`` (``compare``, ``optimize``)
    calibrate_cameras.py    ``calibrate-cameras``
    calibrate.py            ``calibrate`` (a microlens array from a white image)
    devices.py              ``devices``
    preflight.py            what every verb refuses about a scene and its files before work, shared with ``check``
"""
