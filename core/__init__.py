"""Auto3R core: everything that does not need Blender. Never import bpy here."""
import sys

# Auto3R never uses torch.compile. torch's optimisers import torch._dynamo, which loads triton's
# native library where the installed torch has it (PyPI's Linux CUDA builds): beside Blender's own
# libraries that segfaults (seen in bpy 5.3.1 with torch 2.13.0+cu130). Present triton as absent,
# as in torch's CPU builds, unless something has already imported it.
sys.modules.setdefault("triton", None)
