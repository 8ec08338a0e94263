"""The ``flame-tomography`` command line: a thin layer over the backend, one module per verb
(each with ``add_parser(sub)`` and its command); ``main.main`` is the entry point.

    main.py                 the parser (a loop over the verbs' modules), the one-line errors and exit statuses
    args.py                 argparse types that refuse a bad value with one line; the --device help;
                            a group's default sub-command
    messages.py             warnings as one line each; a scene's set-up warnings
    preflight.py            what every verb refuses about a scene and its files before work, shared with ``check``
    simulate.py             ``simulate``
    check.py                ``check``
    study.py                ``study`` (``angular``, ``reconstruction``, ``design``, ``quality``)
    bench.py                ``bench`` (``products``, the default; ``build``, ``reconstruction``, ``sequence``,
                            ``scaling``, ``assembled``)
    reconstruct.py          ``reconstruct``
    reconstruct_sequence.py ``reconstruct-sequence``
    demo.py                 ``demo``
    calibrate_cameras.py    ``calibrate-cameras``
    calibrate.py            ``calibrate`` (a microlens array from a white image)
    design.py               ``design`` (``compare``, ``optimize``)
    devices.py              ``devices``
    preflight.py            what every verb refuses about a scene and its files before work, shared with ``check``
    preflight.py            what every verb refuses about a scene and its files before work, shared with ``check``

``demo``, ``study`` and ``bench`` run ``flame_tomography.experiments`` (imported only when they
run); the experiments import nothing from here.
"""
