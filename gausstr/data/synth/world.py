"""Procedural driving scenes: roads, sidewalks, verges, buildings, vegetation and objects.

A scene lives in its own *global* frame (metres, z up, the ground is the plane z = 0). It holds

* a road network: roads made of straight :class:`Seg` and circular :class:`Arc` pieces, each
  with a half width (driveable surface) and a sidewalk width; everything else on the ground is
  terrain (patches of it carry the prompt "grass");
* solids: yaw-oriented boxes (centre, half size, yaw, Occ3D label, prompt index into
  :data:`~gausstr.data.synth.text.ALL_PROMPTS`, instance id, colour). Objects made of several
  boxes (a car's body and cabin, a tree's trunk and crown, a traffic light's pole and head)
  share one instance id per part that has its own prompt;
* the ego trajectory: frame ``k`` of the scene puts the ego on the main road's right lane,
  ``speed`` metres further along it than frame ``k - 1`` (2 Hz key frames as in nuScenes).

Instance ids: 0 sky / no hit, 1 road, 2 sidewalk, 3 terrain, 4 grass, boxes from
:data:`FIRST_BOX_INSTANCE` on. Sizes are realistic (a car ~4.5 x 1.9 x 1.6 m, a bus ~12 x 2.6 x
3.2 m, a pedestrian 0.5 x 0.4 x 1.75 m); every Occ3D class that occurs in nuScenes (1..11 and
13..16) is placed near the ego's path in every scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...classes import OCC3D_COLORS
from .roads import Arc, Seg, _locate, _pieces_frame
from .text import ALL_PROMPTS

__all__ = ["Seg", "Arc", "Scene", "generate_scene", "GROUND_INSTANCES", "FIRST_BOX_INSTANCE",
           "PROMPT_INDEX", "SKY_PROMPT"]

PROMPT_INDEX = {p: i for i, p in enumerate(ALL_PROMPTS)}
SKY_PROMPT = PROMPT_INDEX["sky"]
# instance id -> (Occ3D label, prompt) for the ground surfaces; 0 is the sky.
GROUND_INSTANCES = {0: (17, "sky"), 1: (11, "road"), 2: (13, "sidewalk"), 3: (14, "terrain"),
                    4: (14, "grass")}
FIRST_BOX_INSTANCE = 5

BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION, MOTORCYCLE, PEDESTRIAN, CONE, TRAILER, TRUCK = range(
    1, 11)
MANMADE, VEGETATION = 15, 16


# ------------------------------------------------------------------------------------------
# scene


@dataclass
class Scene:
    """One procedural scene (see the module docstring). Box arrays have ``M`` rows."""

    name: str
    roads: list  # list of roads; a road is a list of pieces; roads[0] is the ego's
    centre: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [M, 3] m
    half: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [M, 3] m
    yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [M] rad
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))  # [M] Occ3D
    prompt: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [M]
    instance: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [M]
    color: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [M, 3] in [0, 1]
    ego_s0: float = 0.0  # arc length of frame 0 along roads[0] (m)
    speed: float = 5.0  # metres per frame
    lane_offset: float = -3.5  # lateral offset of the ego lane (m, + = left)
    grass_phase: tuple = (0.0, 0.0, 0.0, 0.0)
    num_instances: int = FIRST_BOX_INSTANCE
    instance_label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))
    instance_prompt: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def pieces(self) -> list:
        return [pc for road in self.roads for pc in road]

    def ego_pose(self, frame: int) -> np.ndarray:
        """``[4, 4]`` ego-to-global pose of frame ``frame`` (the ego on its lane, level)."""
        s = self.ego_s0 + frame * self.speed
        p, h = _pieces_frame(self.roads[0], s)
        n = np.array([-math.sin(h), math.cos(h)])
        xy = p + self.lane_offset * n
        T = np.eye(4)
        T[:2, :2] = [[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]]
        T[:2, 3] = xy
        return T

    def ground(self, xy: np.ndarray) -> np.ndarray:
        """Ground instance id ``[N]`` int64 (1 road, 2 sidewalk, 3 terrain, 4 grass) of global
        points ``xy [N, 2]`` (m)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(xy), 3, np.int64)
        walk = np.full(len(xy), np.inf)
        road = np.zeros(len(xy), bool)
        for pc in self.pieces:
            d = pc.distance(xy)
            road |= d < pc.hw
            walk = np.minimum(walk, d - pc.hw - pc.sw)
        a, b, c, d = self.grass_phase
        g = (np.sin(0.11 * xy[:, 0] + 0.07 * xy[:, 1] + a) + np.sin(-0.05 * xy[:, 0]
             + 0.13 * xy[:, 1] + b) + 0.5 * np.sin(0.31 * xy[:, 0] + c)
             * np.sin(0.29 * xy[:, 1] + d))
        out[g > 0.2] = 4
        out[walk < 0] = 2
        out[road] = 1
        return out

    def lane_mark(self, xy: np.ndarray) -> np.ndarray:
        """Bool ``[N]``: on a painted centre line (for the pictures only)."""
        m = np.zeros(len(xy), bool)
        for pc in self.pieces:
            m |= pc.distance(xy) < 0.12
        return m


class _Builder:
    """Accumulates boxes with collision / placement checks."""

    def __init__(self, scene: Scene, rng: np.random.Generator, ego_path: np.ndarray):
        self.sc = scene
        self.rng = rng
        self.boxes: list[tuple] = []
        self.rects = np.zeros((0, 5))  # claimed footprints: x, y, yaw, half length, half width
        self.ego_path = ego_path  # [P, 2] global points the ego passes
        self.next_instance = FIRST_BOX_INSTANCE
        self.inst_label: list[int] = []
        self.inst_prompt: list[int] = []

    # -- checks
    @staticmethod
    def footprint(x, y, yaw, hx, hy) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        u = np.array([[i, j] for i in (-1, 0, 1) for j in (-1, 0, 1)], dtype=np.float64)
        loc = u * [hx, hy]
        return np.stack([x + c * loc[:, 0] - s * loc[:, 1], y + s * loc[:, 0] + c * loc[:, 1]], 1)

    def road_margin(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point: min over pieces of (distance - hw) and of (distance - hw - sw)."""
        a = np.full(len(pts), np.inf)
        b = np.full(len(pts), np.inf)
        for pc in self.sc.pieces:
            d = pc.distance(pts)
            a = np.minimum(a, d - pc.hw)
            b = np.minimum(b, d - pc.hw - pc.sw)
        return a, b

    def free(self, x, y, yaw, hx, hy) -> bool:
        """True when the footprint rectangle overlaps no claimed one (separating axes)."""
        if len(self.rects) == 0:
            return True
        B = self.rects
        d = B[:, :2] - [x, y]
        ua = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]])
        ub = np.stack([np.stack([np.cos(B[:, 2]), np.sin(B[:, 2])], -1),
                       np.stack([-np.sin(B[:, 2]), np.cos(B[:, 2])], -1)], 1)  # [N, 2, 2]
        sep = np.zeros(len(B), bool)
        for axes in (np.broadcast_to(ua, ub.shape), ub):
            for k in range(2):
                n = axes[:, k]  # [N, 2]
                ra = hx * np.abs(n @ ua[0]) + hy * np.abs(n @ ua[1])
                rb = (B[:, 3] * np.abs((n * ub[:, 0]).sum(1))
                      + B[:, 4] * np.abs((n * ub[:, 1]).sum(1)))
                sep |= np.abs((d * n).sum(1)) >= ra + rb
        return bool(sep.all())

    def clear_of_ego(self, pts: np.ndarray, margin: float = 1.8) -> bool:
        d = np.linalg.norm(pts[:, None, :] - self.ego_path[None], axis=-1)
        return bool(d.min() > margin)

    # -- adding
    def new_instance(self, label: int, prompt: str) -> int:
        i = self.next_instance
        self.next_instance += 1
        self.inst_label.append(label)
        self.inst_prompt.append(PROMPT_INDEX[prompt])
        return i

    def box(self, inst: int, x, y, yaw, size, z0=0.0, color=None, forward=0.0, side=0.0):
        """Box of ``size = (length, width, height)`` with its base at ``z0``, shifted
        ``forward`` / ``side`` metres in its own frame."""
        L, W, H = size
        c, s = math.cos(yaw), math.sin(yaw)
        cx = x + c * forward - s * side
        cy = y + s * forward + c * side
        label = self.inst_label[inst - FIRST_BOX_INSTANCE]
        if color is None:
            base = np.array(OCC3D_COLORS[label], dtype=np.float64) / 255.0
            color = np.clip(base * self.rng.uniform(0.75, 1.15) + self.rng.normal(0, 0.04, 3),
                            0, 1)
        self.boxes.append((cx, cy, z0 + H / 2, L / 2, W / 2, H / 2, yaw, label,
                           self.inst_prompt[inst - FIRST_BOX_INSTANCE], inst, *color))

    def claim(self, x, y, yaw, hx, hy):
        self.rects = np.concatenate([self.rects, [[x, y, yaw, hx, hy]]])

    def finish(self):
        sc = self.sc
        a = np.array(self.boxes, dtype=np.float64).reshape(-1, 13)
        order = np.argsort(-(a[:, 3] * a[:, 4] * a[:, 5]), kind="stable")  # big first
        a = a[order]
        sc.centre, sc.half, sc.yaw = a[:, 0:3], a[:, 3:6], a[:, 6]
        sc.label = a[:, 7].astype(np.uint8)
        sc.prompt = a[:, 8].astype(np.int64)
        sc.instance = a[:, 9].astype(np.int64)
        sc.color = a[:, 10:13]
        sc.num_instances = self.next_instance
        gl = [GROUND_INSTANCES[i][0] for i in range(FIRST_BOX_INSTANCE)]
        gp = [PROMPT_INDEX[GROUND_INSTANCES[i][1]] for i in range(FIRST_BOX_INSTANCE)]
        sc.instance_label = np.array(gl + self.inst_label, np.uint8)
        sc.instance_prompt = np.array(gp + self.inst_prompt, np.int64)


# ------------------------------------------------------------------------------------------
# object templates: each tries to place one object at (x, y, yaw); returns True on success


def _vehicle(b: _Builder, kind: int, x, y, yaw) -> bool:
    rng = b.rng
    if kind == CAR:
        L, W, H = rng.uniform(4.0, 4.9), rng.uniform(1.75, 2.0), rng.uniform(1.45, 1.75)
    elif kind == TRUCK:
        L, W, H = rng.uniform(6.5, 9.0), rng.uniform(2.4, 2.6), rng.uniform(3.0, 3.6)
    elif kind == BUS:
        L, W, H = rng.uniform(10.5, 12.5), rng.uniform(2.5, 2.6), rng.uniform(3.0, 3.4)
    elif kind == TRAILER:
        L, W, H = rng.uniform(7.5, 12.0), rng.uniform(2.4, 2.6), rng.uniform(3.4, 3.9)
    elif kind == CONSTRUCTION:
        L, W, H = rng.uniform(5.5, 7.5), rng.uniform(2.5, 3.0), rng.uniform(2.8, 3.4)
    else:
        raise ValueError(kind)
    fp = b.footprint(x, y, yaw, L / 2 + 0.3, W / 2 + 0.3)
    rect = (x, y, yaw, L / 2 + 0.3, W / 2 + 0.2)
    if not (b.free(*rect) and b.clear_of_ego(fp)):
        return False
    inner, _ = b.road_margin(fp)
    if np.any(inner > 0.3):  # must stay on the driveable surface
        return False
    b.claim(*rect)
    names = {CAR: "car", TRUCK: "truck", BUS: "bus", TRAILER: "trailer",
             CONSTRUCTION: "construction vehicle"}
    inst = b.new_instance(kind, names[kind])
    if kind == CAR:
        b.box(inst, x, y, yaw, (L, W, 0.55 * H), z0=0.15)
        b.box(inst, x, y, yaw, (0.55 * L, 0.92 * W, 0.45 * H), z0=0.15 + 0.55 * H,
              forward=-0.06 * L)
    elif kind == TRUCK:
        cab = 2.2
        b.box(inst, x, y, yaw, (cab, W, 0.85 * H), z0=0.3, forward=L / 2 - cab / 2)
        b.box(inst, x, y, yaw, (L - cab - 0.2, W, H - 0.5), z0=0.5, forward=-(cab + 0.2) / 2)
    elif kind == BUS:
        b.box(inst, x, y, yaw, (L, W, H - 0.3), z0=0.3)
    elif kind == TRAILER:
        b.box(inst, x, y, yaw, (L, W, H - 1.0), z0=1.0)
        b.box(inst, x, y, yaw, (0.8, W - 0.4, 1.0), z0=0.0, forward=-L / 2 + 1.5)
    else:  # construction vehicle: body, cab, boom
        b.box(inst, x, y, yaw, (L, W, 0.5 * H), z0=0.2)
        b.box(inst, x, y, yaw, (0.4 * L, 0.8 * W, 0.5 * H), z0=0.2 + 0.5 * H,
              forward=-0.15 * L)
        b.box(inst, x, y, yaw, (0.7 * L, 0.35, 0.35), z0=H - 0.1, forward=0.35 * L)
    return True


def _small(b: _Builder, kind: int, x, y, yaw, need_sidewalk: bool = False) -> bool:
    rng = b.rng
    size = {
        PEDESTRIAN: (rng.uniform(0.4, 0.6), rng.uniform(0.35, 0.5), rng.uniform(1.55, 1.9)),
        BICYCLE: (rng.uniform(1.6, 1.8), 0.55, rng.uniform(1.0, 1.15)),
        MOTORCYCLE: (rng.uniform(1.9, 2.2), 0.8, rng.uniform(1.15, 1.4)),
        BARRIER: (rng.uniform(1.8, 2.5), 0.55, rng.uniform(0.9, 1.1)),
        CONE: (0.4, 0.4, rng.uniform(0.6, 0.8)),
    }[kind]
    L, W, H = size
    fp = b.footprint(x, y, yaw, L / 2, W / 2)
    rect = (x, y, yaw, L / 2 + 0.15, W / 2 + 0.15)
    if not (b.free(*rect) and b.clear_of_ego(fp, 1.6)):
        return False
    if need_sidewalk:
        inner, _ = b.road_margin(fp)
        if np.any(inner < 0.1):
            return False
    b.claim(*rect)
    names = {PEDESTRIAN: "person", BICYCLE: "bicycle", MOTORCYCLE: "motorcycle",
             BARRIER: "barrier", CONE: "cone"}
    inst = b.new_instance(kind, names[kind])
    if kind == PEDESTRIAN:
        shirt = tuple(rng.uniform(0.1, 0.9, 3))
        b.box(inst, x, y, yaw, (0.7 * L, 0.8 * W, 0.5 * H), z0=0.0)  # legs
        b.box(inst, x, y, yaw, (L, W, 0.36 * H), z0=0.5 * H, color=shirt)  # torso
        b.box(inst, x, y, yaw, (0.22, 0.2, 0.14 * H), z0=0.86 * H)  # head
    elif kind in (BICYCLE, MOTORCYCLE):
        b.box(inst, x, y, yaw, (L, 0.12 if kind == BICYCLE else 0.35, 0.75 * H), z0=0.0)
        b.box(inst, x, y, yaw, (0.5, W, 0.25 * H), z0=0.75 * H, forward=-0.1 * L)
    elif kind == BARRIER:
        b.box(inst, x, y, yaw, (L, W, 0.35 * H), z0=0.0)
        b.box(inst, x, y, yaw, (L, 0.4 * W, 0.65 * H), z0=0.35 * H)
    else:
        b.box(inst, x, y, yaw, (0.4, 0.4, 0.06), z0=0.0)
        b.box(inst, x, y, yaw, (0.22, 0.22, H - 0.06), z0=0.06)
    return True


def _static(b: _Builder, kind: str, x, y, yaw, size=None) -> bool:
    """Buildings, walls, fences, hedges, trees, poles, traffic lights, street signs, hydrants."""
    rng = b.rng
    if kind == "building":
        L, W, H = size
    elif kind in ("wall", "fence", "hedge"):
        L = size[0]
        W = {"wall": 0.35, "fence": 0.12, "hedge": rng.uniform(0.8, 1.3)}[kind]
        H = {"wall": rng.uniform(1.6, 3.0), "fence": rng.uniform(1.1, 1.6),
             "hedge": rng.uniform(1.0, 1.8)}[kind]
    elif kind == "tree":
        L = W = rng.uniform(2.5, 5.0)
        H = rng.uniform(4.5, 8.5)
    else:
        L = W = 0.6
        H = 3.0
    hr = {"tree": 0.4 * L, "pole": 0.3, "traffic light": 0.3, "street sign": 0.4,
          "fire hydrant": 0.3}
    rect = (x, y, yaw, hr.get(kind, L / 2), hr.get(kind, W / 2))
    fp = b.footprint(x, y, yaw, L / 2, W / 2) if kind in ("building", "wall", "fence",
                                                           "hedge") else np.array([[x, y]])
    inner, outer = b.road_margin(fp)
    if kind in ("building", "wall", "fence", "hedge") and np.any(outer < 0.2):
        return False
    if kind == "tree" and np.any(inner < 0.8):
        return False
    if kind in ("pole", "traffic light", "street sign", "fire hydrant") and np.any(inner < 0.2):
        return False
    if not (b.free(*rect) and b.clear_of_ego(fp, 1.6)):
        return False
    if kind in ("building", "tree"):  # crowns and roofs must not hang over the road
        big = b.footprint(x, y, yaw, L / 2, W / 2)
        if np.any(b.road_margin(big)[0] < 0.3) or not b.clear_of_ego(big, 2.0):
            return False
    b.claim(*rect)
    if kind == "building":
        inst = b.new_instance(MANMADE, "building")
        tint = np.clip(np.array(OCC3D_COLORS[MANMADE]) / 255.0 * rng.uniform(0.55, 1.1)
                       + rng.normal(0, 0.06, 3), 0, 1)
        b.box(inst, x, y, yaw, (L, W, H), color=tint)
    elif kind in ("wall", "fence"):
        inst = b.new_instance(MANMADE, kind)
        b.box(inst, x, y, yaw, (L, W, H))
    elif kind == "hedge":
        inst = b.new_instance(VEGETATION, "vegetation")
        b.box(inst, x, y, yaw, (L, W, H))
    elif kind == "tree":
        inst = b.new_instance(VEGETATION, "vegetation")
        trunk = rng.uniform(1.8, 3.0)
        b.box(inst, x, y, yaw, (0.35, 0.35, trunk + 0.3), color=(0.35, 0.25, 0.15))
        b.box(inst, x, y, yaw, (L, W, H - trunk), z0=trunk)
        b.box(inst, x, y, yaw + 0.6, (0.7 * L, 0.7 * W, 0.8), z0=H - 0.2)
    elif kind == "pole":
        inst = b.new_instance(MANMADE, "pole")
        h = rng.uniform(5.0, 8.0)
        b.box(inst, x, y, yaw, (0.22, 0.22, h), color=(0.45, 0.45, 0.48))
        b.box(inst, x, y, yaw, (0.25, 1.4, 0.18), z0=h - 0.2, side=-0.6,
              color=(0.5, 0.5, 0.5))
    elif kind == "traffic light":
        pole = b.new_instance(MANMADE, "pole")
        h = rng.uniform(2.6, 3.4)
        b.box(pole, x, y, yaw, (0.18, 0.18, h), color=(0.3, 0.3, 0.32))
        head = b.new_instance(MANMADE, "traffic light")
        b.box(head, x, y, yaw, (0.35, 0.4, 1.0), z0=h, color=(0.12, 0.12, 0.1))
    elif kind == "street sign":
        pole = b.new_instance(MANMADE, "pole")
        b.box(pole, x, y, yaw, (0.1, 0.1, 2.0), color=(0.6, 0.6, 0.62))
        plate = b.new_instance(MANMADE, "street sign")
        b.box(plate, x, y, yaw, (0.08, 0.8, 0.7), z0=2.0,
              color=rng.choice([(0.8, 0.1, 0.1), (0.1, 0.3, 0.8), (0.9, 0.8, 0.1)]))
    elif kind == "fire hydrant":
        inst = b.new_instance(MANMADE, "fire hydrant")
        b.box(inst, x, y, yaw, (0.35, 0.35, 0.75), color=(0.85, 0.1, 0.08))
    else:
        raise ValueError(kind)
    return True


# ------------------------------------------------------------------------------------------


def _place_along(b: _Builder, piece, s, offset, fn, *args, yaw_extra=0.0, **kw) -> bool:
    p, h = piece.frame(s)
    n = np.array([-math.sin(h), math.cos(h)])
    xy = p + offset * n
    return fn(b, *args, float(xy[0]), float(xy[1]), float(h) + yaw_extra, **kw)


_LAYOUTS = ("straight", "bend", "intersection", "junction")
_ROAD_VEHICLES = (CAR, TRUCK, BUS, TRAILER, CONSTRUCTION)
# guaranteed near the start of the ego path, in this order (the RNG draws follow it)
_REQUIRED_CLASSES = (CAR, CAR, TRUCK, BUS, TRAILER, CONSTRUCTION, PEDESTRIAN, PEDESTRIAN,
                     BICYCLE, MOTORCYCLE, BARRIER, BARRIER, CONE, CONE)
_REQUIRED_STATICS = ("traffic light", "street sign", "fire hydrant", "pole", "tree")


def generate_scene(seed: int, index: int, frames: int) -> Scene:
    """Build scene ``index`` of a dataset seeded by ``seed`` (deterministic).

    The ego's ``frames`` poses (:meth:`Scene.ego_pose`) start on the main road at least 60 m
    from its ends; objects are placed along all roads within ~70 m of the ego's path.
    """
    rng = np.random.default_rng([int(seed), int(index), 0x5EED])
    half_width = float(rng.choice([6.5, 7.0, 8.0]))
    sidewalk = float(rng.uniform(2.5, 4.0))
    layout = _LAYOUTS[(index + int(rng.integers(4))) % 4]
    main, side_roads = _road_network(rng, layout, half_width, sidewalk)
    scene = _new_scene(rng, f"scene-{seed:03d}-{index:04d}", layout, main, side_roads,
                       half_width)
    ego_xy = np.array([scene.ego_pose(f)[:2, 3] for f in range(frames)])
    builder = _Builder(scene, rng, _ego_lane_path(scene, main, frames))
    # 1. guaranteed objects of every class near the start of the ego path
    _place_required(builder, main, scene.ego_s0, half_width, sidewalk)
    # 2. roadside: buildings / walls / hedges / parks, both sides of every piece
    _place_roadside(builder, ego_xy)
    # 3. street furniture and trees on the sidewalks, traffic lights at junction corners
    _place_street_furniture(builder, ego_xy)
    _place_junction_lights(builder, main)
    # 4. more traffic and people
    for piece, s in _piece_samples(builder, ego_xy, 5.0, 14.0):
        _place_traffic(builder, piece, s)
    builder.finish()
    return scene


def _road_network(rng: np.random.Generator, layout: str, half_width: float,
                  sidewalk: float) -> tuple[list, list]:
    """``(main road pieces, side roads as single Segs)`` of a layout (half width, sidewalk in m)."""
    main: list = []
    side_roads: list = []
    if layout == "bend":
        lead_in = float(rng.uniform(80, 100))  # length of the straight before the bend (m)
        radius = float(rng.uniform(30, 55))
        sweep = float(rng.choice([-1, 1]) * rng.uniform(math.radians(40), math.radians(90)))
        main.append(Seg((-lead_in, 0.0), (rng.uniform(0, 10), 0.0), half_width, sidewalk))
        end = main[0].p1
        sgn = 1.0 if sweep > 0 else -1.0
        centre = (end[0], end[1] + sgn * radius)
        arc = Arc(centre, radius, -sgn * math.pi / 2, sweep, half_width, sidewalk)
        main.append(arc)
        p, h = arc.frame(arc.length)
        main.append(Seg(tuple(p), tuple(p + 100 * np.array([math.cos(h), math.sin(h)])),
                        half_width, sidewalk))
        return main, side_roads
    main.append(Seg((-100.0, 0.0), (140.0, 0.0), half_width, sidewalk))
    if layout in ("intersection", "junction"):
        x0 = float(rng.uniform(18, 40))
        side_half_width = float(rng.choice([5.0, 6.0, 7.0]))
        y1 = -90.0 if layout == "intersection" else 0.0
        if layout == "junction" and rng.random() < 0.5:
            side_roads.append(Seg((x0, 0.0), (x0, -90.0), side_half_width, sidewalk))
        else:
            side_roads.append(Seg((x0, y1), (x0, 90.0), side_half_width, sidewalk))
    return main, side_roads


def _new_scene(rng: np.random.Generator, name: str, layout: str, main: list, side_roads: list,
               half_width: float) -> Scene:
    """The box-less :class:`Scene`: grass phase (rad), ego start (m along ``main``), speed (m)."""
    grass_phase = tuple(float(v) for v in rng.uniform(0, 2 * math.pi, 4))
    bend = layout == "bend"
    ego_s0 = float(main[0].length - rng.uniform(15, 40)) if bend else 100.0
    scene = Scene(name=name, roads=[main] + [[road] for road in side_roads], ego_s0=ego_s0,
                  speed=float(rng.uniform(3.5, 6.0)), lane_offset=-half_width / 2,
                  grass_phase=grass_phase)
    if bend:
        scene.ego_s0 = max(scene.ego_s0, 60.0)
    else:
        scene.ego_s0 = 100.0 - float(rng.uniform(0, 10))
    return scene


def _ego_lane_path(scene: Scene, main: list, frames: int) -> np.ndarray:
    """``[P, 2]`` global xy (m) of the ego lane every 0.75 m, 10 m beyond both end frames."""
    s_lo = scene.ego_s0 - 10
    s_hi = scene.ego_s0 + (frames - 1) * scene.speed + 10
    points = []
    for s in np.arange(s_lo, s_hi + 0.5, 0.75):
        p, h = _pieces_frame(main, s)
        points.append(p + scene.lane_offset * np.array([-math.sin(h), math.cos(h)]))
    return np.array(points)


def _near_ego(ego_xy: np.ndarray, piece, s, reach: float = 75.0) -> bool:
    """True when ``piece``'s centre at ``s`` (m) is within ``reach`` (m) of ``ego_xy [F, 2]``."""
    p, _ = piece.frame(s)
    return float(np.min(np.linalg.norm(ego_xy - p, axis=1))) < reach


def _piece_samples(builder: _Builder, ego_xy: np.ndarray, step_lo: float, step_hi: float):
    """Lazy (piece, s) pairs near ``ego_xy [F, 2]``, random ``step_lo..step_hi`` m apart."""
    rng = builder.rng
    for piece in builder.sc.pieces:
        s = float(rng.uniform(0, step_hi))
        while s < piece.length:
            if _near_ego(ego_xy, piece, s):
                yield piece, s
            s += float(rng.uniform(step_lo, step_hi))


def _place_required(builder: _Builder, main: list, s0: float, half_width: float,
                    sidewalk: float) -> None:
    """Every class within -15..35 m of arc length ``s0`` (m) on ``main``, 60 tries each."""
    rng = builder.rng
    for obj_class in _REQUIRED_CLASSES:
        for _ in range(60):
            piece, s_local = _locate(main, s0 + float(rng.uniform(-15, 35)))
            if _try_required_object(builder, piece, s_local, obj_class, half_width, sidewalk):
                break
    for what in _REQUIRED_STATICS:
        for _ in range(60):
            piece, s_local = _locate(main, s0 + float(rng.uniform(-15, 35)))
            side = float(rng.choice([-1.0, 1.0]))
            offset = side * (half_width + (float(rng.uniform(0.3, 0.7)) if what != "tree"
                                           else sidewalk))
            if _place_along(builder, piece, s_local, offset, _static, what,
                            yaw_extra=0.0 if side > 0 else math.pi):
                break


def _try_required_object(builder: _Builder, piece, s: float, obj_class: int, half_width: float,
                         sidewalk: float) -> bool:
    """One try at class ``obj_class`` at ``s`` (m) of ``piece``: lane, kerb or sidewalk."""
    rng = builder.rng
    if obj_class in _ROAD_VEHICLES:
        offset = float(rng.choice([half_width / 2, -(half_width - 1.4), half_width - 1.4]))
        flip = math.pi if offset > 0 and rng.random() < 0.8 else 0.0
        return _place_along(builder, piece, s, offset, _vehicle, obj_class, yaw_extra=flip)
    if obj_class in (BARRIER, CONE):
        offset = float(rng.choice([-1, 1])) * (half_width - float(rng.uniform(0.3, 1.0)))
        return _place_along(builder, piece, s, offset, _small, obj_class,
                            yaw_extra=float(rng.normal(0, 0.1)))
    offset = float(rng.choice([-1, 1])) * (half_width + float(rng.uniform(0.4, sidewalk - 0.3)))
    yaw_extra = float(rng.uniform(-math.pi, math.pi)) if obj_class == PEDESTRIAN else 0.0
    return _place_along(builder, piece, s, offset, _small, obj_class, yaw_extra=yaw_extra,
                        need_sidewalk=True)


def _place_roadside(builder: _Builder, ego_xy: np.ndarray) -> None:
    """Roadside blocks on both sides of every piece within 90 m of ``ego_xy [F, 2]``."""
    rng = builder.rng
    for piece in builder.sc.pieces:
        for side in (-1.0, 1.0):
            s = float(rng.uniform(0, 10))
            while s < piece.length:
                if not _near_ego(ego_xy, piece, s, 90.0):
                    s += 10.0
                    continue
                s += _place_roadside_block(builder, piece, s, side) + float(rng.uniform(0.5, 6.0))


def _place_roadside_block(builder: _Builder, piece, s: float, side: float) -> float:
    """One block at ``s`` (m) on ``side`` (+1 left) of ``piece``; returns its length (m)."""
    rng = builder.rng
    style = rng.choice(["building", "building", "building", "wall", "hedge", "fence", "park"])
    length = float(rng.uniform(8, 26)) if style == "building" else float(rng.uniform(5, 15))
    verge = float(rng.uniform(0.5, 5.0))
    if style == "building":
        width = float(rng.uniform(8, 16))
        height = float(rng.uniform(5, 22))
        offset = side * (piece.hw + piece.sw + verge + width / 2)
        _place_along(builder, piece, s + length / 2, offset, _static, "building",
                     size=(length, width, height))
    elif style == "park":
        for _ in range(int(rng.integers(2, 6))):
            offset = side * (piece.hw + piece.sw + float(rng.uniform(2.5, 12)))
            _place_along(builder, piece, s + float(rng.uniform(0, length)), offset, _static,
                         "tree")
    else:
        offset = side * (piece.hw + piece.sw + verge)
        _place_along(builder, piece, s + length / 2, offset, _static, style, size=(length,))
    return length


def _place_street_furniture(builder: _Builder, ego_xy: np.ndarray) -> None:
    """Trees, poles, signs, hydrants, lights on sidewalks near ``ego_xy [F, 2]``."""
    rng = builder.rng
    for piece, s in _piece_samples(builder, ego_xy, 6.0, 16.0):
        side = float(rng.choice([-1.0, 1.0]))
        what = rng.choice(["tree", "tree", "pole", "street sign", "fire hydrant",
                           "traffic light"], p=[0.3, 0.2, 0.2, 0.12, 0.1, 0.08])
        if what == "tree":
            offset = side * (piece.hw + piece.sw - 0.2 + float(rng.uniform(0.0, 3.0)))
        else:
            offset = side * (piece.hw + float(rng.uniform(0.3, 0.7)))
        yaw_extra = 0.0 if side > 0 else math.pi
        _place_along(builder, piece, s, offset, _static, str(what), yaw_extra=yaw_extra)


def _place_junction_lights(builder: _Builder, main: list) -> None:
    """Traffic lights at both corners of both ends of every side road (0.5 m off its edge)."""
    for road in builder.sc.roads[1:]:
        piece = road[0]
        for s in (piece.hw + main[0].hw + 1.0, piece.length - piece.hw - main[0].hw - 1.0):
            for side in (-1.0, 1.0):
                _place_along(builder, piece, min(max(s, 0.5), piece.length - 0.5),
                             side * (piece.hw + 0.5), _static, "traffic light")


def _place_traffic(builder: _Builder, piece, s: float) -> None:
    """Vehicle (55 %), sidewalk person / two-wheeler (30 %) or barrier / cone row at ``s`` (m)."""
    rng = builder.rng
    r = rng.random()
    if r < 0.55:
        obj_class = int(rng.choice([CAR, CAR, CAR, CAR, TRUCK, BUS, TRAILER, CONSTRUCTION]))
        offset = float(rng.choice([piece.hw / 2, -piece.hw / 2, piece.hw - 1.4,
                                   -(piece.hw - 1.4)]))
        flip = math.pi if offset > 0 else 0.0
        _place_along(builder, piece, s, offset, _vehicle, obj_class,
                     yaw_extra=flip + float(rng.normal(0, 0.03)))
    elif r < 0.85:
        obj_class = int(rng.choice([PEDESTRIAN, PEDESTRIAN, PEDESTRIAN, BICYCLE, MOTORCYCLE]))
        side = float(rng.choice([-1.0, 1.0]))
        offset = side * (piece.hw + float(rng.uniform(0.4, piece.sw - 0.3)))
        yaw_extra = float(rng.uniform(-math.pi, math.pi)) if obj_class == PEDESTRIAN else 0.0
        _place_along(builder, piece, s, offset, _small, obj_class, yaw_extra=yaw_extra,
                     need_sidewalk=True)
    else:
        side = float(rng.choice([-1.0, 1.0]))
        obj_class = int(rng.choice([BARRIER, CONE]))
        for k in range(int(rng.integers(2, 5))):
            offset = side * (piece.hw - 0.6)
            _place_along(builder, piece, s + k * (2.6 if obj_class == BARRIER else 1.5), offset,
                         _small, obj_class)
