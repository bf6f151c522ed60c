"""Our own held-out objects for judging the uncertainty model on shapes it has never seen.

    .venv/bin/python bench/holdout_objects.py --out out/holdout     (writes out/holdout/NAME.blend)

The uncertainty networks are trained on research/procedural.py's random objects: joined
primitives with noise / Voronoi / wave / checker / magic colour ramps. These objects are built
differently (lathed profiles, swept tubes, boolean cuts, assembled furniture) and most carry a
texture the generator never makes (brick, fine high-detail noise, thin stripes, a painted
label), so a correlation measured on them says how the model generalises. Categories:
concave (mug, bowl, crate), self-occluding (chair, knot), specular (vase, gear), textured
(globe, mug, knot, crate). Deterministic; nothing random. Used by bench/uq_correlation.py
(``--objects out/holdout/mug.blend,...`` or ``--objects holdout``). Never tune on the reserved
pybullet_data meshes: these are the development-side stand-ins for unseen objects.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from auto3r.core import threads

threads.configure()

CATEGORIES = {"mug": "concave, textured (brick)", "bowl": "concave, glossy", "vase": "specular (metal)",
              "chair": "self-occluding, thin parts", "knot": "self-occluding, textured (fine checker)",
              "crate": "concave (see-through), textured (brick)", "gear": "specular (metal), concave teeth",
              "globe": "fine texture (high-detail noise)"}


def _mesh_object(name, verts, faces):
    import bpy
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(map(float, v)) for v in verts], [], [tuple(map(int, f)) for f in faces])
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def lathe(name, profile, segments=48):
    """Revolve a polyline of (r, z) about z (a closed surface when the profile starts and ends on the axis)."""
    prof = np.asarray(profile, float)
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    verts = [(r * math.cos(t), r * math.sin(t), z) for r, z in prof for t in a]
    faces = []
    n = len(prof)
    for i in range(n - 1):
        for j in range(segments):
            k = (j + 1) % segments
            faces.append((i * segments + j, i * segments + k, (i + 1) * segments + k, (i + 1) * segments + j))
    return _mesh_object(name, verts, faces)


def tube(name, curve, radius, sides=12):
    """A closed tube along a closed curve (N x 3 points), frames by parallel transport."""
    p = np.asarray(curve, float)
    n = len(p)
    t = np.roll(p, -1, 0) - np.roll(p, 1, 0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    u = np.cross(t[0], [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    frames = []
    for i in range(n):
        u = u - t[i] * (u @ t[i])
        u /= np.linalg.norm(u)
        frames.append((u, np.cross(t[i], u)))
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    verts = [p[i] + radius * (math.cos(s) * frames[i][0] + math.sin(s) * frames[i][1]) for i in range(n) for s in a]
    faces = [(i * sides + j, i * sides + (j + 1) % sides, ((i + 1) % n) * sides + (j + 1) % sides,
              ((i + 1) % n) * sides + j) for i in range(n) for j in range(sides)]
    return _mesh_object(name, verts, faces)


def _box(name, size, loc):
    import bpy
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=loc)
    o = bpy.context.active_object
    o.name = name
    o.scale = size
    bpy.ops.object.transform_apply(location=False, rotation=False, scale=True)
    return o


def _join(objs, name):
    from auto3r.research.procedural import join_parts
    o = join_parts(objs)
    o.name = name
    return o


def _smooth(obj):
    obj.data.polygons.foreach_set("use_smooth", np.ones(len(obj.data.polygons), dtype=bool))


def _apply(obj, kind, **props):
    import bpy
    m = obj.modifiers.new(kind.title(), kind)
    for k, v in props.items():
        setattr(m, k, v)
    with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj]):
        bpy.ops.object.modifier_apply(modifier=m.name)


def material(name, base=(0.8, 0.8, 0.8), roughness=0.5, metallic=0.0, texture=None, scale=5.0, colors=None):
    """A Principled material; ``texture``: brick, noise (fine, high detail), stripes, checker, voronoi."""
    from auto3r.auto3r_addon.scene import principled_material
    mat, nodes, links, bsdf = principled_material(name)
    bsdf.inputs["Base Color"].default_value = (*base, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Metallic"].default_value = metallic
    if texture is None:
        return mat
    texco = nodes.new("ShaderNodeTexCoord")
    c1, c2 = colors or ((0.6, 0.15, 0.05), (0.9, 0.85, 0.7))
    if texture == "brick":
        tex = nodes.new("ShaderNodeTexBrick")
        tex.inputs["Color1"].default_value = (*c1, 1.0)
        tex.inputs["Color2"].default_value = (*[0.7 * x for x in c1], 1.0)
        tex.inputs["Mortar"].default_value = (*c2, 1.0)
        out = tex.outputs["Color"]
    elif texture == "checker":
        tex = nodes.new("ShaderNodeTexChecker")
        tex.inputs["Color1"].default_value = (*c1, 1.0)
        tex.inputs["Color2"].default_value = (*c2, 1.0)
        out = tex.outputs["Color"]
    elif texture in ("noise", "stripes", "voronoi"):
        if texture == "noise":
            tex = nodes.new("ShaderNodeTexNoise")
            tex.inputs["Detail"].default_value = 15.0
            tex.inputs["Roughness"].default_value = 0.7
        elif texture == "stripes":
            tex = nodes.new("ShaderNodeTexWave")
            tex.wave_type = "BANDS"
            tex.bands_direction = "Z"
        else:
            tex = nodes.new("ShaderNodeTexVoronoi")
        ramp = nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.interpolation = "CONSTANT" if texture == "stripes" else "LINEAR"
        ramp.color_ramp.elements[0].color = (*c1, 1.0)
        ramp.color_ramp.elements[1].color = (*c2, 1.0)
        ramp.color_ramp.elements[1].position = 0.5
        key = "Fac" if "Fac" in tex.outputs else "Distance"
        links.new(tex.outputs[key], ramp.inputs["Fac"])
        out = ramp.outputs["Color"]
    else:
        raise ValueError(texture)
    tex.inputs["Scale"].default_value = scale
    links.new(texco.outputs["Object"], tex.inputs["Vector"])
    links.new(out, bsdf.inputs["Base Color"])
    return mat


def build_mug():
    outer = [(0.0, 0.0), (0.38, 0.0), (0.40, 0.03), (0.40, 0.9), (0.36, 0.9), (0.36, 0.07), (0.0, 0.07)]
    body = lathe("mug", outer)
    handle = tube("handle", [(0.40 + 0.18 * math.cos(t) + 0.02, 0.0, 0.45 + 0.26 * math.sin(t))
                             for t in np.linspace(-math.pi / 2, math.pi / 2, 24)] +
                  [(0.40, 0.0, 0.45 + 0.26 * math.sin(t)) for t in np.linspace(math.pi / 2, -math.pi / 2, 6)[1:-1]],
                  0.04, sides=10)
    obj = _join([body, handle], "mug")
    obj.data.materials.append(material("mug_brick", texture="brick", scale=4.0, roughness=0.25,
                                       colors=((0.55, 0.12, 0.05), (0.92, 0.9, 0.82))))
    return obj


def build_bowl():
    prof = [(0.0, 0.0), (0.22, 0.0), (0.25, 0.04)]
    prof += [(0.25 + 0.3 * math.sin(t), 0.04 + 0.32 * (1 - math.cos(t))) for t in np.linspace(0.1, 1.45, 10)]
    prof += [(0.53 * math.sin(t) + 0.0, 0.06 + 0.33 * (1 - math.cos(t))) for t in np.linspace(1.4, 0.05, 10)]
    prof += [(0.0, 0.07)]
    obj = lathe("bowl", prof, 64)
    _smooth(obj)
    obj.data.materials.append(material("bowl_glaze", texture="voronoi", scale=6.0, roughness=0.08,
                                       colors=((0.05, 0.18, 0.45), (0.75, 0.85, 0.95))))
    return obj


def build_vase():
    z = np.linspace(0, 1.2, 20)
    r = 0.16 + 0.12 * np.sin(z * 4.2) + 0.08 * z
    prof = [(0.0, 0.0)] + list(zip(r, z)) + [(r[-1] - 0.02, 1.2), (r[-1] - 0.03, 1.0), (0.0, 1.0)]
    obj = lathe("vase", prof, 64)
    _smooth(obj)
    obj.data.materials.append(material("vase_brass", base=(0.85, 0.6, 0.25), roughness=0.12, metallic=1.0))
    return obj


def build_chair():
    parts = [_box("seat", (0.8, 0.8, 0.08), (0, 0, 0.5))]
    for x in (-0.36, 0.36):
        for y in (-0.36, 0.36):
            parts.append(_box(f"leg{x}{y}", (0.07, 0.07, 0.5), (x, y, 0.25)))
        parts.append(_box(f"post{x}", (0.07, 0.07, 0.65), (x, 0.36, 0.85)))
    for z in (0.8, 0.98, 1.14):
        parts.append(_box(f"rail{z}", (0.72, 0.05, 0.06), (0, 0.36, z)))
    obj = _join(parts, "chair")
    obj.data.materials.append(material("chair_wood", texture="stripes", scale=9.0, roughness=0.6,
                                       colors=((0.35, 0.18, 0.07), (0.6, 0.38, 0.18))))
    return obj


def build_knot():
    t = np.linspace(0, 2 * np.pi, 160, endpoint=False)
    r = 0.3 + 0.13 * np.cos(3 * t)
    curve = np.stack([r * np.cos(2 * t), r * np.sin(2 * t), 0.13 * np.sin(3 * t)], 1)
    obj = tube("knot", curve, 0.065, sides=14)
    _smooth(obj)
    obj.data.materials.append(material("knot_checker", texture="checker", scale=18.0, roughness=0.4,
                                       colors=((0.9, 0.8, 0.1), (0.1, 0.1, 0.35))))
    return obj


def build_crate():
    import bpy
    crate = _box("crate", (0.8, 0.8, 0.8), (0, 0, 0))
    for axis in range(3):
        size = [0.55, 0.55, 0.55]
        size[axis] = 1.2
        cut = _box(f"cut{axis}", tuple(size), (0, 0, 0))
        crate.select_set(True)
        m = crate.modifiers.new("Cut", "BOOLEAN")
        m.operation, m.object = "DIFFERENCE", cut
        with bpy.context.temp_override(object=crate, active_object=crate, selected_objects=[crate]):
            bpy.ops.object.modifier_apply(modifier=m.name)
        bpy.data.objects.remove(cut, do_unlink=True)
    _apply(crate, "BEVEL", width=0.015, segments=2)
    crate.data.materials.append(material("crate_brick", texture="brick", scale=3.0, roughness=0.7,
                                         colors=((0.25, 0.35, 0.6), (0.95, 0.95, 0.9))))
    return crate


def build_gear():
    import bpy
    bpy.ops.mesh.primitive_cylinder_add(radius=0.4, depth=0.18, vertices=64)
    parts = [bpy.context.active_object]
    for k in range(14):
        a = 2 * math.pi * k / 14
        tooth = _box(f"tooth{k}", (0.12, 0.08, 0.18), (0.44 * math.cos(a), 0.44 * math.sin(a), 0))
        tooth.rotation_euler = (0, 0, a)
        parts.append(tooth)
    parts.append(lathe("hub", [(0.0, 0.09), (0.15, 0.09), (0.15, 0.2), (0.08, 0.2), (0.08, 0.1), (0.0, 0.1)], 32))
    gear = _join(parts, "gear")
    gear.rotation_euler = (math.radians(60), 0, 0)
    gear.data.materials.append(material("gear_steel", base=(0.75, 0.77, 0.8), roughness=0.2, metallic=1.0))
    return gear


def build_globe():
    import bpy
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.5, segments=64, ring_count=32)
    obj = bpy.context.active_object
    obj.name = "globe"
    _smooth(obj)
    obj.data.materials.append(material("globe_noise", texture="noise", scale=14.0, roughness=0.5,
                                       colors=((0.1, 0.3, 0.1), (0.85, 0.75, 0.5))))
    return obj


BUILDERS = {"mug": build_mug, "bowl": build_bowl, "vase": build_vase, "chair": build_chair, "knot": build_knot,
            "crate": build_crate, "gear": build_gear, "globe": build_globe}


def holdout_paths(root="out/holdout", names=None) -> list[str]:
    return [str(Path(root) / f"{n}.blend") for n in (names or BUILDERS)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/holdout")
    ap.add_argument("--names", default=",".join(BUILDERS))
    args = ap.parse_args()
    import bpy
    from auto3r.auto3r_addon import scene as S
    from auto3r.core.fileio import ensure_writable_dir
    root = Path(ensure_writable_dir(args.out))
    for name in [n for n in args.names.split(",") if n]:
        if name not in BUILDERS:
            raise SystemExit(f"unknown held-out object {name!r}: use {', '.join(BUILDERS)}")
        S.reset_scene()
        obj = BUILDERS[name]()
        for o in list(bpy.data.objects):
            if o is not obj:
                bpy.data.objects.remove(o, do_unlink=True)
        path = root / f"{name}.blend"
        tmp = root / f".{name}.tmp.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp), compress=True)
        tmp.replace(path)
        print(f"{name:6s} {len(obj.data.vertices):6d} vertices  {CATEGORIES[name]:40s} {path}", flush=True)


if __name__ == "__main__":
    main()
