"""Triangle meshes of the synthetic world's objects, built with trimesh.

Every builder returns a mesh in the object's own frame — x along the heading, y to the left, z up,
origin at the centre of the footprint on the ground — whose axis-aligned bounds are exactly
``[-dx/2, dx/2] x [-dy/2, dy/2] x [0, dz]``. The labelled 3D box is therefore the tight box of the
mesh, and every LiDAR return on the mesh lies inside the label (up to range noise).
"""

from __future__ import annotations

import numpy as np
import trimesh

__all__ = ["build_mesh", "MESH_KINDS"]


def _box(extents, centre) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def _hull(vertices) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(vertices, dtype=np.float64))


def _cylinder(radius, length, centre, axis: str, sections: int = 10) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=length, sections=sections)
    if axis == "y":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    elif axis == "x":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation(centre)
    return m


def _fit(mesh: trimesh.Trimesh, size) -> trimesh.Trimesh:
    """Scale and move ``mesh`` per axis so that its bounds are exactly the box of ``size``."""
    dx, dy, dz = size
    lo, hi = mesh.bounds
    scale = np.array([dx, dy, dz]) / (hi - lo)
    v = (mesh.vertices - lo) * scale + np.array([-dx / 2, -dy / 2, 0.0])
    return trimesh.Trimesh(vertices=v, faces=mesh.faces, process=False)


def car(size, rng: np.random.Generator) -> trimesh.Trimesh:
    """A body with a sloped bonnet and boot, a tapered cabin and four wheels."""
    length, width, height = 4.0, 1.7, 1.5  # canonical; _fit rescales to the sampled size
    wheel_r = rng.uniform(0.29, 0.35)
    sill = wheel_r * rng.uniform(0.8, 1.0)
    belt = height * rng.uniform(0.55, 0.65)
    nose = belt - rng.uniform(0.05, 0.2)
    tail = belt - rng.uniform(0.0, 0.12)
    hl, hw = length / 2, width / 2
    body = _hull([
        [-hl, -hw, sill], [-hl, hw, sill], [hl, -hw, sill], [hl, hw, sill],
        [hl, -hw * 0.95, nose], [hl, hw * 0.95, nose], [-hl, -hw * 0.95, tail], [-hl, hw * 0.95, tail],
        [hl * 0.55, -hw, belt], [hl * 0.55, hw, belt], [-hl * 0.7, -hw, belt], [-hl * 0.7, hw, belt],
    ])
    front = hl * rng.uniform(0.15, 0.4)  # windscreen base
    back = -hl * rng.uniform(0.55, 0.95)  # rear window base (a hatchback reaches the tail)
    roof_f, roof_b = front - rng.uniform(0.5, 0.8), back + rng.uniform(0.2, 0.5)
    cw = hw * rng.uniform(0.8, 0.9)
    cabin = _hull([
        [front, -hw * 0.97, belt], [front, hw * 0.97, belt],
        [back, -hw * 0.97, belt], [back, hw * 0.97, belt],
        [roof_f, -cw, height], [roof_f, cw, height], [roof_b, -cw, height], [roof_b, cw, height],
    ])
    axle = hl * rng.uniform(0.6, 0.7)
    parts = [body, cabin]
    for x in (-axle, axle):
        for y in (-hw + 0.12, hw - 0.12):
            parts.append(_cylinder(wheel_r, 0.22, [x, y, wheel_r], "y"))
    return _fit(trimesh.util.concatenate(parts), size)


def pedestrian(size, rng: np.random.Generator) -> trimesh.Trimesh:
    """Legs in a stride, a torso, arms and a head."""
    h = 1.75
    stride = rng.uniform(0.0, 0.35)
    leg_h = h * 0.47
    parts = [
        _box([0.16, 0.15, leg_h], [stride / 2, -0.1, leg_h / 2]),
        _box([0.16, 0.15, leg_h], [-stride / 2, 0.1, leg_h / 2]),
        _box([0.28, 0.42, h * 0.33], [0.0, 0.0, leg_h + h * 0.165]),
        _box([0.12, 0.1, h * 0.32], [stride / 3, -0.27, leg_h + h * 0.17]),
        _box([0.12, 0.1, h * 0.32], [-stride / 3, 0.27, leg_h + h * 0.17]),
        trimesh.creation.icosphere(subdivisions=1, radius=0.11).apply_translation([0.0, 0.0, h - 0.11]),
    ]
    if rng.random() < 0.3:  # a backpack
        parts.append(_box([0.18, 0.32, 0.4], [-0.22, 0.0, leg_h + h * 0.2]))
    return _fit(trimesh.util.concatenate(parts), size)


def cyclist(size, rng: np.random.Generator) -> trimesh.Trimesh:
    """Two wheels and a frame, with a rider leaning over the handlebar."""
    r = rng.uniform(0.3, 0.35)
    base = 1.05
    parts = [
        _cylinder(r, 0.05, [-base / 2, 0.0, r], "y", sections=12),
        _cylinder(r, 0.05, [base / 2, 0.0, r], "y", sections=12),
        _box([base, 0.05, 0.06], [0.0, 0.0, r + 0.15]),
        _box([0.06, 0.05, 0.45], [base / 2 - 0.08, 0.0, r + 0.3]),
        _box([0.06, 0.55, 0.05], [base / 2 - 0.1, 0.0, r + 0.55]),  # handlebar sets the width
        _box([0.15, 0.3, 0.5], [-0.15, 0.0, r + 0.45]),  # legs and hips
        _hull([[-0.25, -0.2, r + 0.65], [-0.25, 0.2, r + 0.65],
               [-0.05, -0.2, r + 0.65], [-0.05, 0.2, r + 0.65],
               [0.15, -0.2, r + 1.05], [0.15, 0.2, r + 1.05], [0.3, -0.2, r + 1.0], [0.3, 0.2, r + 1.0]]),
        trimesh.creation.icosphere(subdivisions=1, radius=0.12).apply_translation([0.3, 0.0, r + 1.2]),
    ]
    return _fit(trimesh.util.concatenate(parts), size)


def trailer(size, rng: np.random.Generator) -> trimesh.Trimesh:
    """A box body on one or two axles with a tow bar."""
    l, w, h = size
    r = 0.35
    body_len = l - 0.8
    parts = [_box([body_len, w, h - 2 * r * 0.7], [-0.4, 0.0, 2 * r * 0.7 + (h - 2 * r * 0.7) / 2]),
             _box([0.8, 0.1, 0.1], [body_len / 2 - 0.4 + 0.4, 0.0, r + 0.1])]
    axles = [-0.4] if rng.random() < 0.5 else [-0.9, 0.1]
    for x in axles:
        for y in (-w / 2 + 0.12, w / 2 - 0.12):
            parts.append(_cylinder(r, 0.2, [x, y, r], "y"))
    return _fit(trimesh.util.concatenate(parts), size)


def wall(size, rng: np.random.Generator) -> trimesh.Trimesh:
    """A building facade or garden wall: a slab, sometimes with a recessed top storey."""
    l, w, h = size
    parts = [_box([l, w, h], [0.0, 0.0, h / 2])]
    if rng.random() < 0.4 and h > 3:
        parts = [_box([l, w, h * 0.7], [0.0, 0.0, h * 0.35]),
                 _box([l * 0.9, w * 0.6, h * 0.3], [0.0, -w * 0.2, h * 0.85])]
    return _fit(trimesh.util.concatenate(parts), size)


def pole(size, rng: np.random.Generator) -> trimesh.Trimesh:
    """A lamp post or sign post, with a lamp arm or a sign plate at the top."""
    l, w, h = size
    parts = [_cylinder(0.08, h, [0.0, 0.0, h / 2], "z", sections=8)]
    if rng.random() < 0.5:
        parts.append(_box([l, 0.08, 0.08], [l / 2 - 0.08, 0.0, h - 0.1]))
    else:
        parts.append(_box([0.05, w, 0.5], [0.0, 0.0, h - 0.4]))
    return _fit(trimesh.util.concatenate(parts), size)


def bush(size, rng: np.random.Generator) -> trimesh.Trimesh:
    """An irregular blob: an icosphere with jittered vertices, flattened at the ground."""
    m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    v = m.vertices * rng.uniform(0.8, 1.15, size=(len(m.vertices), 1))
    v[:, 2] = np.maximum(v[:, 2], -0.4)
    return _fit(trimesh.Trimesh(vertices=v, faces=m.faces, process=False), size)


MESH_KINDS = {
    "car": car, "pedestrian": pedestrian, "cyclist": cyclist,
    "trailer": trailer, "wall": wall, "pole": pole, "bush": bush,
}


def build_mesh(kind: str, size, rng: np.random.Generator) -> trimesh.Trimesh:
    """A mesh of ``kind`` (one of :data:`MESH_KINDS`) filling the box ``size = (dx, dy, dz)`` exactly."""
    try:
        builder = MESH_KINDS[kind]
    except KeyError:
        raise ValueError(f"kind: expected one of {sorted(MESH_KINDS)}, got {kind!r}") from None
    size = tuple(float(s) for s in size)
    if len(size) != 3 or min(size) <= 0:
        raise ValueError(f"size: expected three positive numbers (dx, dy, dz), got {size}")
    return builder(size, rng)
