"""Flame Tomography: the Blender extension and its Blender-free backend.

Importing this package imports nothing from Blender; ``register()`` and
``unregister()`` load the add-on lazily.
"""


def register():
    from .addon import register as _register
    _register()


def unregister():
    from .addon import unregister as _unregister
    _unregister()
