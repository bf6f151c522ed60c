"""Blender UI panels."""
