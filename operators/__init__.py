"""Blender operators (thin: properties -> config -> auto3r_addon/core)."""
