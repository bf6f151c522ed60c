"""Batch digitisation (no bpy): inputs and names (inputs.py), one object per process (runner.py),
the scheduler on this machine (driver.py) or on a Ray cluster (ray_pool.py), the report (report.py).
The per-object process itself is auto3r_addon/batch_worker.py (it imports Blender)."""
