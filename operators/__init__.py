"""Blender operators (thin: properties -> config -> auto3r_addon/core): io.py, scan.py and
calibrate.py each list their CLASSES, which the root ``__init__.py`` registers."""
