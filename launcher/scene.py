"""Foxglove well-known messages (JSON encoding) for the 3D panel: vehicles, their slots, the graph's edges.

Field names follow Foxglove's schemas (foxglove.SceneUpdate, foxglove.FrameTransforms); Foxglove recognises
a channel by its schema name, so the messages only need to carry these fields. Frame "world" is the run's
world frame, ENU, z up, metres (Foxglove's 3D panel is z-up too).
"""

from __future__ import annotations

from collections.abc import Mapping

WORLD_FRAME = "world"
VEHICLE_DIAMETER_M = 0.3
SLOT_SIZE_M = 0.15
EDGE_THICKNESS_PX = 2.0
LINE_LIST = 2  # foxglove.LineType

# One colour per vehicle id (matplotlib's tab10, so the figures and the 3D scene agree).
PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
           (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))

Vec3 = tuple[float, float, float]


def colour(vid: int, alpha: float = 1.0) -> dict:
    r, g, b = PALETTE[(vid - 1) % len(PALETTE)]
    return {"r": r, "g": g, "b": b, "a": alpha}


def stamp(t_s: float) -> dict:
    sec = int(t_s // 1)
    return {"sec": max(0, sec), "nsec": max(0, min(999_999_999, int(round((t_s - sec) * 1e9))))}


def _xyz(p: Vec3) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _pose(p: Vec3) -> dict:
    return {"position": _xyz(p), "orientation": dict(_IDENTITY)}


def scene_update(t_s: float, positions: Mapping[int, Vec3], desired: Mapping[int, Vec3],
                 phases: Mapping[int, str], edges: list[tuple[int, int]], virtual: set[int]) -> dict:
    """One entity per vehicle (sphere at p, a translucent cube at p^d, a label), one for the edges."""
    ts = stamp(t_s)
    ents = []
    for vid, p in sorted(positions.items()):
        size = VEHICLE_DIAMETER_M * (0.5 if vid in virtual else 1.0)
        e = {"timestamp": ts, "frame_id": WORLD_FRAME, "id": f"vehicle_{vid}", "lifetime": {"sec": 0, "nsec": 0},
             "frame_locked": False, "metadata": [{"key": "phase", "value": phases.get(vid, "")}],
             "spheres": [{"pose": _pose(p), "size": _xyz((size, size, size)),
                          "color": colour(vid, 0.4 if vid in virtual else 1.0)}],
             "cubes": [], "lines": [], "arrows": [], "cylinders": [], "triangles": [], "models": [],
             "texts": [{"pose": _pose((p[0], p[1], p[2] + 0.3)), "billboard": True, "font_size": 14.0,
                        "scale_invariant": True, "color": colour(vid), "text": f"{vid} {phases.get(vid, '')}"}]}
        if vid in desired:
            e["cubes"].append({"pose": _pose(desired[vid]), "size": _xyz((SLOT_SIZE_M,) * 3),
                               "color": colour(vid, 0.35)})
        ents.append(e)
    pts = []
    for j, i in edges:
        if i in positions and j in positions:
            pts += [_xyz(positions[j]), _xyz(positions[i])]
    ents.append({"timestamp": ts, "frame_id": WORLD_FRAME, "id": "edges", "lifetime": {"sec": 0, "nsec": 0},
                 "frame_locked": False, "metadata": [], "spheres": [], "cubes": [], "arrows": [], "cylinders": [],
                 "triangles": [], "models": [], "texts": [],
                 "lines": [{"type": LINE_LIST, "pose": _pose((0.0, 0.0, 0.0)), "thickness": EDGE_THICKNESS_PX,
                            "scale_invariant": True, "points": pts, "color": {"r": 0.6, "g": 0.6, "b": 0.6, "a": 0.8},
                            "colors": [], "indices": []}]})
    return {"deletions": [], "entities": ents}


def frame_transforms(t_s: float, positions: Mapping[int, Vec3]) -> dict:
    """world -> vehicle_<id>, translation only (the state carries no attitude)."""
    ts = stamp(t_s)
    return {"transforms": [{"timestamp": ts, "parent_frame_id": WORLD_FRAME, "child_frame_id": f"vehicle_{vid}",
                            "translation": _xyz(p), "rotation": dict(_IDENTITY)}
                           for vid, p in sorted(positions.items())]}
