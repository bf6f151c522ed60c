"""Random procedural objects for the uncertainty model's training data (Blender side).

An object is a composition of 1-4 primitives (cube, UV/ico sphere, cylinder, cone, torus, and
an organic "blob": a fine ico sphere displaced by a clouds texture) with random transforms and
modifiers (bevel, subdivision, displacement by a noise texture, twist/bend/taper), joined into
one mesh. Every part gets a random Principled material:
a solid colour or a procedural texture (noise, Voronoi, wave, checker, magic) through a random
colour ramp, roughness from mirror-like to matte, and a chance of being metallic or coated, so
non-Lambertian surfaces are covered. Deterministic under the generator it is given.
Blender's monkey is left out on purpose: it is the benchmark's `suzanne`, and the uncertainty
model is never trained on a benchmark object.
"""
from __future__ import annotations

import math

import bpy
import numpy as np

from .data import PART_SETS
from ..auto3r_addon.scene import principled_material

PRIMITIVES = ("cube", "uv_sphere", "ico_sphere", "cylinder", "cone", "torus", "blob")
# parts a few pixels wide or see-through (``parts="thin"``): where error hides from a score that
# follows the rendered area (legs, rails, crates, grilles)
THIN_PRIMITIVES = ("rods", "legs", "lattice", "grille")
TEXTURES = ("solid", "noise", "voronoi", "wave", "checker", "magic")


def _add_primitive(kind: str, rng: np.random.Generator):
    ops = bpy.ops.mesh
    if kind == "cube":
        ops.primitive_cube_add(size=1.0)
    elif kind == "uv_sphere":
        ops.primitive_uv_sphere_add(radius=0.5, segments=32, ring_count=16)
    elif kind == "ico_sphere":
        ops.primitive_ico_sphere_add(radius=0.5, subdivisions=int(rng.integers(1, 4)))
    elif kind == "cylinder":
        ops.primitive_cylinder_add(radius=0.5, depth=1.0, vertices=int(rng.integers(6, 33)))
    elif kind == "cone":
        ops.primitive_cone_add(radius1=0.5, radius2=float(rng.uniform(0, 0.3)), depth=1.0,
                               vertices=int(rng.integers(5, 33)))
    elif kind == "torus":
        ops.primitive_torus_add(major_radius=0.4, minor_radius=float(rng.uniform(0.08, 0.2)))
    elif kind == "blob":
        ops.primitive_ico_sphere_add(radius=0.5, subdivisions=5)
        tex = bpy.data.textures.new("UQBlobClouds", "CLOUDS")
        tex.noise_scale = float(rng.uniform(0.3, 0.8))
        m = bpy.context.active_object.modifiers.new("Blob", "DISPLACE")
        m.texture, m.strength, m.mid_level = tex, float(rng.uniform(0.15, 0.35)), 0.5
    elif kind in THIN_PRIMITIVES:
        return _add_thin_part(kind, rng)
    else:
        raise ValueError(f"unknown primitive {kind!r}")
    return bpy.context.active_object


def _rod(a, b, radius: float):
    """A cylinder of ``radius`` from point a to point b (object mode, selected, active)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    bpy.ops.mesh.primitive_cylinder_add(radius=radius, depth=max(length, 1e-3), vertices=8,
                                        location=tuple(float(x) for x in (a + b) / 2))
    obj = bpy.context.active_object
    obj.rotation_mode = "QUATERNION"
    obj.rotation_quaternion = _z_to(d / max(length, 1e-9))
    bpy.ops.object.transform_apply(location=True, rotation=True, scale=True)  # the new rod only
    obj.rotation_mode = "XYZ"
    return obj


def _z_to(d) -> tuple:
    """Quaternion (w, x, y, z) turning +z onto the unit vector d."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c < -0.999999:
        return (0.0, 1.0, 0.0, 0.0)
    axis = np.cross(z, d)
    q = np.array([1.0 + c, *axis])
    q /= np.linalg.norm(q)
    return tuple(float(x) for x in q)


def join_parts(parts):
    """Join ``parts`` into the first one (made active); the joined object."""
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    for o in parts:
        o.select_set(True)
    bpy.context.view_layer.objects.active = parts[0]
    if len(parts) > 1:
        with bpy.context.temp_override(active_object=parts[0], selected_editable_objects=parts,
                                       selected_objects=parts):
            bpy.ops.object.join()
    return parts[0]


def _add_thin_part(kind: str, rng: np.random.Generator):
    """Thin or see-through geometry in the unit box, as one object with its transforms applied."""
    if kind == "rods":      # 3-7 struts in random directions through the box
        r = float(rng.uniform(0.012, 0.04))
        rods = [_rod(rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.5, 0.5, 3), r)
                for _ in range(int(rng.integers(3, 8)))]
        obj = join_parts(rods)
    elif kind == "legs":    # a table/chair frame: 3-4 legs, rails between them, sometimes a top
        r = float(rng.uniform(0.015, 0.045))
        w, d, h = rng.uniform(0.3, 0.5), rng.uniform(0.3, 0.5), rng.uniform(0.35, 0.5)
        n = int(rng.integers(3, 5))
        corners = [(w * np.cos(a), d * np.sin(a)) for a in
                   (np.arange(n) * 2 * np.pi / n + (np.pi / 4 if n == 4 else 0))]
        parts = [_rod((x, y, -h), (x, y, h * rng.uniform(0.2, 1.0)), r) for x, y in corners]
        z = float(rng.uniform(-0.6, 0.3) * h)
        for k in range(n):
            if rng.random() < 0.7:
                (x0, y0), (x1, y1) = corners[k], corners[(k + 1) % n]
                parts.append(_rod((x0, y0, z), (x1, y1, z), r * 0.8))
        if rng.random() < 0.5:
            bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, h * 0.2))
            top = bpy.context.active_object
            top.scale = (2.2 * w, 2.2 * d, float(rng.uniform(0.02, 0.06)))
            bpy.ops.object.transform_apply(location=False, rotation=False, scale=True)
            parts.append(top)
        obj = join_parts(parts)
    elif kind == "lattice":  # the edges of a cube, cylinder or sphere as bars: see-through
        base = str(rng.choice(["cube", "cylinder", "ico_sphere"]))
        if base == "cube":
            bpy.ops.mesh.primitive_cube_add(size=1.0)
        elif base == "cylinder":
            bpy.ops.mesh.primitive_cylinder_add(radius=0.5, depth=1.0, vertices=int(rng.integers(6, 17)))
        else:
            bpy.ops.mesh.primitive_ico_sphere_add(radius=0.5, subdivisions=int(rng.integers(1, 3)))
        obj = bpy.context.active_object
        if base != "ico_sphere" and rng.random() < 0.7:
            m = obj.modifiers.new("Cuts", "SUBSURF")
            m.subdivision_type = "SIMPLE"
            m.levels = m.render_levels = int(rng.integers(1, 3))
        m = obj.modifiers.new("Bars", "WIREFRAME")
        m.thickness = float(rng.uniform(0.015, 0.05))
        m.use_even_offset = True
    else:                   # grille: a thin plate with a grid of holes (wireframe of a grid)
        nx, ny = int(rng.integers(3, 12)), int(rng.integers(3, 12))
        bpy.ops.mesh.primitive_grid_add(x_subdivisions=nx, y_subdivisions=ny, size=1.0)
        obj = bpy.context.active_object
        m = obj.modifiers.new("Bars", "WIREFRAME")
        m.thickness = float(rng.uniform(0.012, 0.04))
        if rng.random() < 0.5:  # curved like a basket or a fence panel
            m = obj.modifiers.new("Bend", "SIMPLE_DEFORM")
            m.deform_method, m.angle, m.deform_axis = "BEND", float(rng.uniform(0.8, 3.0)), "X"
    obj.location = (0.0, 0.0, 0.0)
    return obj


def _add_modifiers(obj, rng: np.random.Generator) -> None:
    if rng.random() < 0.4:
        m = obj.modifiers.new("Bevel", "BEVEL")
        m.width = float(rng.uniform(0.01, 0.08))
        m.segments = int(rng.integers(1, 4))
    if rng.random() < 0.5:
        m = obj.modifiers.new("Subsurf", "SUBSURF")
        m.levels = m.render_levels = int(rng.integers(1, 3))
    if rng.random() < 0.35:
        tex = bpy.data.textures.new(f"{obj.name}_disp", "CLOUDS")
        tex.noise_scale = float(rng.uniform(0.15, 0.6))
        if not obj.modifiers or obj.modifiers[-1].type != "SUBSURF":
            s = obj.modifiers.new("SubsurfDisp", "SUBSURF")
            s.levels = s.render_levels = 2
        m = obj.modifiers.new("Displace", "DISPLACE")
        m.texture = tex
        m.strength = float(rng.uniform(0.03, 0.15))
    if rng.random() < 0.3:
        m = obj.modifiers.new("Deform", "SIMPLE_DEFORM")
        m.deform_method = str(rng.choice(["TWIST", "BEND", "TAPER"]))
        m.angle = float(rng.uniform(-1.2, 1.2))
        m.factor = float(rng.uniform(-0.6, 0.6))
        m.deform_axis = str(rng.choice(["X", "Y", "Z"]))


def _random_color(rng: np.random.Generator) -> tuple:
    h, s, v = rng.random(), rng.uniform(0.2, 1.0), rng.uniform(0.15, 1.0)
    import colorsys
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    return (r ** 2.2, g ** 2.2, b ** 2.2, 1.0)  # linear


def random_material(name: str, rng: np.random.Generator) -> "bpy.types.Material":
    mat, nodes, links, bsdf = principled_material(name)
    bsdf.inputs["Roughness"].default_value = float(rng.uniform(0.03, 1.0) ** 0.8)
    bsdf.inputs["Metallic"].default_value = float(rng.uniform(0.4, 1.0)) if rng.random() < 0.3 else 0.0
    for key in ("Coat Weight", "Clearcoat"):
        if key in bsdf.inputs and rng.random() < 0.2:
            bsdf.inputs[key].default_value = float(rng.uniform(0.3, 1.0))
            break
    kind = str(rng.choice(TEXTURES, p=[0.25, 0.25, 0.15, 0.12, 0.13, 0.10]))
    if kind == "solid":
        bsdf.inputs["Base Color"].default_value = _random_color(rng)
        return mat
    texco = nodes.new("ShaderNodeTexCoord")
    scale = float(rng.uniform(1.5, 12.0))
    if kind == "noise":
        tex = nodes.new("ShaderNodeTexNoise")
        tex.inputs["Detail"].default_value = float(rng.uniform(0, 6))
    elif kind == "voronoi":
        tex = nodes.new("ShaderNodeTexVoronoi")
        tex.feature = str(rng.choice(["F1", "F2", "SMOOTH_F1"]))
    elif kind == "wave":
        tex = nodes.new("ShaderNodeTexWave")
        tex.wave_type = str(rng.choice(["BANDS", "RINGS"]))
        tex.inputs["Distortion"].default_value = float(rng.uniform(0, 8))
        scale /= 2
    elif kind == "checker":
        tex = nodes.new("ShaderNodeTexChecker")
    else:
        tex = nodes.new("ShaderNodeTexMagic")
        tex.turbulence_depth = int(rng.integers(1, 4))
        scale /= 3
    tex.inputs["Scale"].default_value = scale
    links.new(texco.outputs["Object"], tex.inputs["Vector"])
    ramp = nodes.new("ShaderNodeValToRGB")
    cr = ramp.color_ramp
    cr.interpolation = str(rng.choice(["LINEAR", "CONSTANT", "EASE"]))
    n = int(rng.integers(2, 5))
    while len(cr.elements) < n:
        cr.elements.new(0.5)
    lo, hi = (0.3, 0.7) if kind == "noise" else (0.0, 1.0)
    for el, pos in zip(cr.elements, np.sort(rng.uniform(lo, hi, n))):
        el.position = float(pos)
        el.color = _random_color(rng)
    fac = tex.outputs["Fac"] if "Fac" in tex.outputs else tex.outputs["Distance"]
    links.new(fac, ramp.inputs["Fac"])
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    if rng.random() < 0.3:  # spatially varying roughness from the same pattern
        links.new(fac, bsdf.inputs["Roughness"])
    return mat


def _random_rotation(rng: np.random.Generator) -> tuple:
    return tuple(float(a) for a in rng.uniform(-math.pi, math.pi, 3))


def build_random_object(rng: np.random.Generator, name: str = "UQObject",
                        parts: str = "base") -> "bpy.types.Object":
    """Compose, modify, material and join a random object in the current scene; returns it.

    ``parts="thin"`` makes each part thin or see-through (THIN_PRIMITIVES) with probability 1/2;
    ``"base"`` draws exactly what it always did, so earlier data regenerates bit for bit."""
    if parts not in PART_SETS:
        raise ValueError(f"parts must be one of {', '.join(PART_SETS)}, got {parts!r}")
    if bpy.context.object is not None and bpy.context.object.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    part_set, parts = parts, []
    n = int(rng.integers(1, 5))
    for k in range(n):
        if part_set == "thin" and rng.random() < 0.5:
            kind = str(rng.choice(THIN_PRIMITIVES, p=[0.25, 0.3, 0.25, 0.2]))
        else:
            kind = str(rng.choice(PRIMITIVES, p=[0.2, 0.16, 0.12, 0.16, 0.12, 0.12, 0.12]))
        obj = _add_primitive(kind, rng)
        obj.name = f"{name}_part{k}"
        obj.location = tuple(float(x) for x in (rng.normal(0, 0.22, 3) if k else np.zeros(3)))
        obj.rotation_euler = _random_rotation(rng)
        s = rng.uniform(0.5, 1.0) * rng.uniform(0.5, 1.5, 3)
        obj.scale = tuple(float(x) for x in s)
        if kind in THIN_PRIMITIVES:  # subdivision or displacement would melt the bars
            if rng.random() < 0.3:
                m = obj.modifiers.new("Deform", "SIMPLE_DEFORM")
                m.deform_method = str(rng.choice(["TWIST", "TAPER"]))
                m.angle, m.factor = float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-0.5, 0.5))
        else:
            _add_modifiers(obj, rng)
        if kind in ("uv_sphere", "ico_sphere", "torus", "blob") or rng.random() < 0.4:
            obj.data.polygons.foreach_set("use_smooth", np.ones(len(obj.data.polygons), dtype=bool))
        obj.data.materials.append(random_material(f"{name}_mat{k}", rng))
        parts.append(obj)
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    for o in parts:
        o.select_set(True)
        bpy.context.view_layer.objects.active = o
        with bpy.context.temp_override(object=o, active_object=o, selected_objects=[o]):
            for m in list(o.modifiers):
                bpy.ops.object.modifier_apply(modifier=m.name)
    obj = join_parts(parts)
    obj.name = name
    if len(obj.data.vertices) == 0:
        raise RuntimeError("procedural object has no vertices")
    return obj
