"""The scene's lights (Blender's watts) as pyrender lights, and as the colour program's uniforms.

Distances are in mm, hence the 1e6 mm^2/m^2. Both conversions were checked against Cycles
(bpy 5.0.1, a diffuse plane 2 m below a 100 W light: measured radiance 0.316 for the point light,
1.257 for a 0.2 m area light; predicted 0.317 and 1.267).

* ``point``: radiant intensity P / (4 pi) W/sr: pyrender ``PointLight`` intensity P / (4 pi) x 1e6.
* ``area`` (square, facing down): a Lambertian emitter, on-axis intensity P / pi W/sr. With
  shadows it is one shadow-mapped ``DirectionalLight`` straight down of irradiance
  (P / pi) / h^2 (h: panel height above the world origin, m). Without: ``grid``^2
  ``SpotLight``s at the panel's cell centres, intensity P / (pi n^2) x 1e6, falling off as
  cos^2 (inner cone 0, outer 90 degrees) instead of cos.
* At most :data:`MAX_POINT` point, :data:`MAX_SPOT` spot and :data:`MAX_DIR` directional lights
  are used (the first ones): the colour program's arrays have these sizes.
* Ambient (no global illumination in a rasteriser): :func:`direct_irradiance` at the world
  origin / pi, times the renderer's ``ambient``, stands in for indirect light.

``pr`` is the imported pyrender module (imported by the renderer once the GL platform is set).
"""
from __future__ import annotations

import numpy as np

from datagen.scene import Light

MM2_PER_M2 = 1e6
MAX_POINT, MAX_SPOT, MAX_DIR = 4, 8, 2


def direct_irradiance(lights) -> float:
    """Irradiance (W/m^2, grey) on a horizontal surface at the world origin from ``lights``."""
    e = 0.0
    for lt in lights:
        p = np.asarray(lt.position_mm, dtype=np.float64) / 1000.0
        d2 = max(float(p @ p), 1e-6)
        cos = max(p[2] / np.sqrt(d2), 0.0)
        power = lt.power_w * float(np.mean(lt.color))
        i0 = power / (4 * np.pi) if lt.kind == "point" else power / np.pi * cos
        e += i0 * cos / d2
    return e


def add_lights(pr, ps, lights: list[Light], *, exposure: float, shadows: bool, grid: int) -> list:
    """Add the scene's lights to the pyrender scene ``ps`` (every intensity times ``exposure``;
    area lights as one directional light with ``shadows``, else ``grid`` x ``grid`` spots);
    returns their nodes in order."""
    ex = exposure
    nodes = []
    for lt in lights:
        color = np.asarray(lt.color, dtype=np.float64)
        pos = np.asarray(lt.position_mm, dtype=np.float64)
        if lt.kind == "point":
            pose = np.eye(4)
            pose[:3, 3] = pos
            nodes.append(ps.add(pr.PointLight(color=color, intensity=lt.power_w / (4 * np.pi) * MM2_PER_M2 * ex),
                                pose=pose))
        elif lt.kind == "area":
            if shadows:
                d_m = max(pos[2] / 1000.0, 1e-3)
                nodes.append(ps.add(pr.DirectionalLight(color=color, intensity=lt.power_w / np.pi / d_m ** 2 * ex),
                                    pose=np.eye(4)))
                continue
            n = grid
            offs = (np.arange(n) + 0.5) / n - 0.5
            for ox in offs:
                for oy in offs:
                    pose = np.eye(4)                      # a spot light shines down its -z
                    pose[:3, 3] = pos + np.array([ox, oy, 0.0]) * float(lt.size_mm)
                    spot = pr.SpotLight(color=color, intensity=lt.power_w / np.pi / n ** 2 * MM2_PER_M2 * ex,
                                        innerConeAngle=0.0, outerConeAngle=np.pi / 2)
                    nodes.append(ps.add(spot, pose=pose))
        else:
            raise ValueError(f"unknown light kind {lt.kind!r} (point, area)")
    return nodes


def light_uniforms(pr, ps, nodes: list) -> dict:
    """The pyrender scene's lights as the colour program's uniform arrays (radiance terms are
    colour x intensity; pyrender's spot cone: scale, offset of the cosine); positions in mm,
    directions unit vectors along which the light travels."""
    def rows(a, n=3):
        return np.asarray(a, dtype=np.float64).reshape(-1, n)
    pts = [n for n in nodes if isinstance(n.light, pr.PointLight)][:MAX_POINT]
    spots = [n for n in nodes if isinstance(n.light, pr.SpotLight)][:MAX_SPOT]
    dirs = [n for n in nodes if isinstance(n.light, pr.DirectionalLight)][:MAX_DIR]
    cones = []
    for n in spots:
        las = 1.0 / max(0.001, np.cos(n.light.innerConeAngle) - np.cos(n.light.outerConeAngle))
        cones.append((las, -np.cos(n.light.outerConeAngle) * las))
    return {
        "ambient": np.asarray(ps.ambient_light, dtype=np.float64),
        "point_pos": rows([ps.get_pose(n)[:3, 3] for n in pts]),
        "point_rad": rows([n.light.color * n.light.intensity for n in pts]),
        "spot_pos": rows([ps.get_pose(n)[:3, 3] for n in spots]),
        "spot_dir": rows([-ps.get_pose(n)[:3, 2] for n in spots]),
        "spot_rad": rows([n.light.color * n.light.intensity for n in spots]),
        "spot_cone": rows(cones, 2),
        "dir_dir": rows([-ps.get_pose(n)[:3, 2] for n in dirs]),
        "dir_rad": rows([n.light.color * n.light.intensity for n in dirs]),
    }
