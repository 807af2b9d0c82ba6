"""Regenerate the geometry data of problems/borescope_3d.toml (units: mm).

    uv run python problems/meshes/make_meshes.py

blade.stl: a 4 mm thick, 60 x 50 mm blade plate across the far side of the chamber, its
front face 10 mm beyond the target (ASCII STL, 12 triangles).
vanes_demo.stl: one vane as a closed mesh (an annular sector slab), used by the tests as a
non-convex mesh; the problem itself models the vanes as prisms (faster, exact).
Also prints the vane outlines used as ``polygon_mm`` of the two ``prism`` obstacles: annular
sectors about the passage arc's centre (70, -80) mm from 40 to 90 deg, 4 mm thick, their
faces 10.5 mm either side of the 80 mm centreline radius (a 21 mm wide passage).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent


def _prism(bottom, top):
    """Closed triangles of a prism from a CCW (seen from +z) bottom polygon and its top copy."""
    n = len(bottom)
    tris = []
    cb = np.mean(bottom, axis=0)
    ct = np.mean(top, axis=0)
    for i in range(n):
        j = (i + 1) % n
        tris.append((cb, bottom[j], bottom[i]))      # bottom faces down
        tris.append((ct, top[i], top[j]))            # top faces up
        tris.append((bottom[i], bottom[j], top[j]))  # sides face out
        tris.append((bottom[i], top[j], top[i]))
    return tris


def annular_sector(cx, cy, r_in, r_out, a0, a1, z0, z1, n=24):
    """Closed, outward-oriented triangles of an annular-sector slab (a0 < a1, deg)."""
    angs = np.radians(np.linspace(a0, a1, n + 1))

    def pt(r, a, z):
        return np.array([cx + r * math.cos(a), cy + r * math.sin(a), z])

    tris = []
    for i in range(n):
        a, b = angs[i], angs[i + 1]
        o0, o1, i0, i1 = (pt(r_out, a, z0), pt(r_out, b, z0), pt(r_in, a, z0), pt(r_in, b, z0))
        O0, O1, I0, I1 = (pt(r_out, a, z1), pt(r_out, b, z1), pt(r_in, a, z1), pt(r_in, b, z1))
        tris += [(i0, o1, o0), (i0, i1, o1)]          # bottom (normal -z)
        tris += [(I0, O0, O1), (I0, O1, I1)]          # top (+z)
        tris += [(o0, o1, O1), (o0, O1, O0)]          # outer wall (radially out)
        tris += [(i1, i0, I0), (i1, I0, I1)]          # inner wall (radially in)
    a, b = angs[0], angs[-1]
    tris += [(pt(r_in, a, z0), pt(r_out, a, z0), pt(r_out, a, z1)),
             (pt(r_in, a, z0), pt(r_out, a, z1), pt(r_in, a, z1))]       # end at a0
    tris += [(pt(r_out, b, z0), pt(r_in, b, z0), pt(r_in, b, z1)),
             (pt(r_out, b, z0), pt(r_in, b, z1), pt(r_out, b, z1))]      # end at a1
    return tris


def box(center, ex, ey, ez, half):
    c = np.asarray(center, float)
    pts = []
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        pts.append(c + sx * half[0] * np.asarray(ex) + sy * half[1] * np.asarray(ey))
    bottom = [p - half[2] * np.asarray(ez) for p in pts]
    top = [p + half[2] * np.asarray(ez) for p in pts]
    return _prism(bottom, top)


def write_stl(path, name, tris):
    lines = [f"solid {name}"]
    for a, b, c in tris:
        n = np.cross(b - a, c - a)
        n = n / (np.linalg.norm(n) or 1.0)
        lines.append(f"  facet normal {n[0]:.6e} {n[1]:.6e} {n[2]:.6e}")
        lines.append("    outer loop")
        for v in (a, b, c):
            lines.append(f"      vertex {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}")
        lines.append("    endloop")
        lines.append("  endfacet")
    lines.append(f"endsolid {name}")
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    # the angular range runs from 40 to 90 deg (CCW) so the polygon is CCW
    write_stl(HERE / "vanes_demo.stl", "vane",
              annular_sector(70.0, -80.0, 65.5, 69.5, 40.0, 90.0, -16.0, 16.0, n=12))
    for label, r_in, r_out in (("inner", 65.5, 69.5), ("outer", 90.5, 94.5)):
        angs = np.radians(np.linspace(40.0, 90.0, 13))
        pts = ([(70 + r_out * math.cos(a), -80 + r_out * math.sin(a)) for a in angs]
               + [(70 + r_in * math.cos(a), -80 + r_in * math.sin(a)) for a in angs[::-1]])
        print(f"{label} vane polygon_mm = [" + ", ".join(f"[{x:.3f}, {y:.3f}]" for x, y in pts)
              + "]")
    t = np.array([math.sin(math.radians(40)), -math.cos(math.radians(40)), 0.0])
    lat = np.cross([0.0, 0.0, 1.0], t)
    mouth = np.array([70 + 80 * math.cos(math.radians(40)), -80 + 80 * math.sin(math.radians(40)),
                      0.0]) + 10.0 * t
    blade_c = mouth + (78.2 + 10.0 + 2.0) * t     # front face 10 mm beyond the target
    write_stl(HERE / "blade.stl", "blade", box(blade_c, lat, [0, 0, 1], t, (30.0, 25.0, 2.0)))
    print("mouth", np.round(mouth, 3), "t", np.round(t, 5), "lat", np.round(lat, 5),
          "blade centre", np.round(blade_c, 3))
