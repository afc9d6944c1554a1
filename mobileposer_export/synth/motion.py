"""Procedural motion library on the 24-joint skeleton, deterministic per seed, 30 fps.

A motion is built as a timeline of segments (walk, run, jumping jacks, squats, ...). Each segment
writes, per frame, the pelvis position and angles, the world targets of both foot joints with their
yaw, the planned foot contacts and the joint angles of the upper body. `finalize` then bounds the
pelvis height so every planted foot stays in reach, solves the legs by IK so planted feet stay put
exactly (no sliding, never below the floor at y = 0), and assembles local rotations.

Segments start and end in the neutral stance (feet side by side, arms down), so any sequence of
segments is continuous: that is how `mixed` makes its transitions.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from reference_runtime.constants import FPS, LEFT_FOOT, N_JOINTS, RIGHT_FOOT, SMPL_PARENTS
from reference_runtime.body.rotations import forward_kinematics
from reference_runtime.body.skeleton import Skeleton, default_skeleton

from mobileposer_export.synth.rig import LEGS, angles_to_local, euler_yxz, foot_rotation, leg_ik, max_pelvis_height, mirror_angles, rot_y

# Locomotion as real walking has it: pace changes, stops, stepping in place, turns, backward and side
# steps, stairs, crouching. slope, zigzag and wander are held out of training (validation.evaluation).
LOCOMOTION_KINDS = ("walk_varied", "march", "turn", "backward", "sidestep", "stairs", "crouch_walk",
                    "slope", "zigzag", "wander")
KINDS = ("walk", "run", "jumping_jacks", "squat", "lunge", "wave", "box", "reach", "sit_stand", "idle",
         "mixed") + LOCOMOTION_KINDS
TERRAIN_KINDS = ("stairs", "slope")  # planted feet stand above y = 0 on these
DEFAULT_HEIGHT_M = 1.75  # body height the default skeleton stands for

SPINE = (3, 6, 9)
NECK, HEAD = 12, 15
L_COLLAR, R_COLLAR, L_SHOULDER, R_SHOULDER, L_ELBOW, R_ELBOW, L_WRIST, R_WRIST = 13, 14, 16, 17, 18, 19, 20, 21
ARM_DOWN = -1.35  # shoulder z-angle lowering the left T-pose arm to the side (right: mirrored)


def scaled_skeleton(height_m: float, base: Skeleton | None = None) -> Skeleton:
    """The default (or given) skeleton scaled uniformly to a body height."""
    base = base or default_skeleton()
    scale = height_m / DEFAULT_HEIGHT_M
    return Skeleton(base.parents, (base.rest_joints * scale).astype(np.float32), f"{base.name}-{height_m:.2f}m")


@dataclass
class Motion:
    """Ground truth of a generated motion."""
    pose: np.ndarray      # (T, 24, 3, 3) local rotations, root = global pelvis rotation
    tran: np.ndarray      # (T, 3) root (pelvis) position, floor at y = 0
    contact: np.ndarray   # (T, 2) planned contacts of the left and right foot joints
    skeleton: Skeleton
    kinds: list[str] = field(default_factory=list)  # segment kind per frame run, for reports
    fps: int = FPS

    @property
    def frames(self) -> int:
        return self.pose.shape[0]

    def joints(self) -> np.ndarray:
        """(T, 24, 3) global joint positions."""
        return forward_kinematics(self.pose, self.skeleton.rest_joints, SMPL_PARENTS, self.tran)[1]


def neutral_angles(n: int) -> np.ndarray:
    """(n, 24, 3) joint angles of the neutral stance: arms down at the sides, elbows soft, legs straight."""
    angles = np.zeros((n, N_JOINTS, 3))
    left_shoulder = np.array([0.0, 0.0, ARM_DOWN])
    left_elbow = np.array([0.0, -0.15, 0.0])
    angles[:, L_SHOULDER] = left_shoulder
    angles[:, R_SHOULDER] = mirror_angles(left_shoulder)
    angles[:, L_ELBOW] = left_elbow
    angles[:, R_ELBOW] = mirror_angles(left_elbow)
    return angles


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def envelope(n: int, ramp: int) -> np.ndarray:
    """0 -> 1 -> 0 over n frames with smooth ramps of `ramp` frames."""
    k = np.arange(n)
    ramp = max(1, min(ramp, n // 2))
    return smoothstep(k / ramp) * smoothstep((n - 1 - k) / ramp)


class Timeline:
    """Accumulates per-frame targets segment by segment."""

    def __init__(self, skeleton: Skeleton, rng: np.random.Generator):
        self.skeleton = skeleton
        self.rng = rng
        rest = skeleton.rest_joints.astype(np.float64)
        self.rest = rest
        self.scale = float(rest[0, 1] - rest[[LEFT_FOOT, RIGHT_FOOT], 1].min()) / 0.935
        self.stand_height = float(-rest[[LEFT_FOOT, RIGHT_FOOT], 1].min()) - 0.01 * self.scale
        self.foot_offsets = rest[[LEFT_FOOT, RIGHT_FOOT]][:, [0, 2]].copy()  # xz of the feet under the pelvis
        self.base = np.zeros(2)       # xz of the pelvis in the neutral stance
        self.heading = 0.0
        self.chunks: list[dict] = []
        self.kinds: list[str] = []

    # state of the neutral stance
    def neutral_feet(self, base=None, heading=None):
        base = self.base if base is None else base
        heading = self.heading if heading is None else heading
        r = rot_y(heading)
        feet = np.zeros((2, 3))
        for s in range(2):
            off = r @ np.array([self.foot_offsets[s, 0], 0.0, self.foot_offsets[s, 1]])
            feet[s] = [base[0] + off[0], 0.0, base[1] + off[2]]
        return feet

    def neutral_upper(self, n: int) -> np.ndarray:
        return neutral_angles(n)

    def add(self, kind: str, pelvis_xz, pelvis_y, pelvis_angles, feet, feet_yaw, contact, upper):
        n = len(pelvis_y)
        self.chunks.append(dict(pelvis_xz=np.asarray(pelvis_xz, float), pelvis_y=np.asarray(pelvis_y, float),
                                pelvis_angles=np.asarray(pelvis_angles, float), feet=np.asarray(feet, float),
                                feet_yaw=np.asarray(feet_yaw, float), contact=np.asarray(contact, bool),
                                upper=np.asarray(upper, float)))
        self.kinds.extend([kind] * n)

    def static_segment(self, kind: str, n: int, pelvis_delta=None, pelvis_y_delta=None, pelvis_angle_delta=None,
                       upper_delta=None, ramp: int = 12):
        """Feet planted in the neutral stance; deltas (in the body's heading frame) fade in and out."""
        env = envelope(n, ramp)[:, None]
        r = rot_y(self.heading)
        xz = np.tile(self.base, (n, 1))
        if pelvis_delta is not None:  # (n, 2): lateral (x, left) and forward (z) in the body frame
            world = np.stack([pelvis_delta[:, 0], np.zeros(n), pelvis_delta[:, 1]], 1) @ r.T
            xz = xz + env * world[:, [0, 2]]
        y = np.full(n, self.stand_height)
        if pelvis_y_delta is not None:
            y = y + env[:, 0] * pelvis_y_delta
        angles = np.tile([0.0, self.heading, 0.0], (n, 1))
        if pelvis_angle_delta is not None:
            angles = angles + env * pelvis_angle_delta
        upper = self.neutral_upper(n)
        if upper_delta is not None:
            upper = upper + env[:, :, None] * upper_delta
        feet = np.tile(self.neutral_feet(), (n, 1, 1))
        yaw = np.tile(self.foot_yaws(), (n, 1))
        self.add(kind, xz, y, angles, feet, yaw, np.ones((n, 2), bool), upper)

    def foot_yaws(self, heading=None):
        heading = self.heading if heading is None else heading
        return np.array([heading, heading])

    def heel_raise(self, pelvis_xz, pelvis_yaw, feet) -> np.ndarray:
        """Heel pitch (T, 2): a foot well behind its hip rolls onto the toe, which lengthens the leg."""
        forward = np.stack([np.sin(pelvis_yaw), np.cos(pelvis_yaw)], 1)
        behind = -np.einsum("tsk,tk->ts", feet[:, :, [0, 2]] - pelvis_xz[:, None], forward)
        raw = 0.7 * smoothstep((behind - 0.12 * self.scale) / (0.3 * self.scale))
        kernel = np.exp(-0.5 * (np.arange(-4, 5) / 1.5) ** 2)
        kernel /= kernel.sum()
        return np.stack([np.convolve(np.pad(raw[:, s], 4, mode="edge"), kernel, mode="valid") for s in range(2)], 1)

    def finalize(self) -> Motion:
        cat = {k: np.concatenate([c[k] for c in self.chunks]) for k in self.chunks[0]}
        n = len(cat["pelvis_y"])
        pelvis_rot = euler_yxz(cat["pelvis_angles"][:, [0, 1, 2]])
        feet, feet_yaw = cat["feet"], cat["feet_yaw"]
        feet_rot = foot_rotation(feet_yaw, self.heel_raise(cat["pelvis_xz"], cat["pelvis_angles"][:, 1], feet))
        bound = max_pelvis_height(self.rest, cat["pelvis_xz"], pelvis_rot, feet, feet_rot)
        limit = bound.min(axis=1)
        y = np.minimum(cat["pelvis_y"], limit)
        kernel = np.exp(-0.5 * (np.arange(-6, 7) / 2.0) ** 2)
        kernel /= kernel.sum()
        smooth = np.convolve(np.pad(y, 6, mode="edge"), kernel, mode="valid")
        y = np.minimum(smooth, limit)  # smoothing must never put a planted foot out of reach
        pelvis_pos = np.stack([cat["pelvis_xz"][:, 0], y, cat["pelvis_xz"][:, 1]], 1)
        pelvis_yaw = cat["pelvis_angles"][:, 1]
        twist = feet_yaw - pelvis_yaw[:, None]
        legs, _ = leg_ik(self.rest, pelvis_pos, pelvis_rot, feet, feet_rot, twist)
        pose = angles_to_local(cat["upper"])
        for (hip, knee, ankle, foot) in LEGS:
            for j in (hip, knee, ankle):
                pose[:, j] = legs[j]
            pose[:, foot] = np.eye(3)
        pose[:, 0] = pelvis_rot
        tran = pelvis_pos - self.rest[0]
        return Motion(pose.astype(np.float32), tran.astype(np.float32), cat["contact"], self.skeleton,
                      self.kinds[:n])


@dataclass
class GaitParams:
    speed: float          # m/s at full pace
    cadence: float        # gait cycles per second (two steps each)
    duty: float           # fraction of a cycle a foot is planted (> 0.5 walking, < 0.5 running)
    lift: float           # swing foot clearance, m
    arm_swing: float      # shoulder swing amplitude, rad
    elbow: float          # elbow flexion, rad
    lean: float           # forward trunk lean, rad
    bob: float            # nominal pelvis vertical oscillation, m
    turn_rate: float      # amplitude of the slowly varying yaw rate, rad/s


def random_gait(rng: np.random.Generator, run: bool, scale: float) -> GaitParams:
    if run:
        speed = rng.uniform(2.2, 3.8) * scale
        return GaitParams(speed, rng.uniform(1.3, 1.55), rng.uniform(0.32, 0.4), rng.uniform(0.10, 0.16) * scale,
                          rng.uniform(0.5, 0.8), rng.uniform(1.3, 1.7), rng.uniform(0.12, 0.25),
                          rng.uniform(0.04, 0.07) * scale, rng.uniform(0.0, 0.35))
    speed = rng.uniform(0.6, 1.8) * scale
    cadence = 0.75 + 0.17 * speed / scale + rng.uniform(-0.05, 0.05)  # faster walks take quicker steps
    return GaitParams(speed, cadence, rng.uniform(0.58, 0.64), rng.uniform(0.05, 0.09) * scale,
                      rng.uniform(0.15, 0.45), rng.uniform(0.15, 0.5), rng.uniform(0.0, 0.08),
                      rng.uniform(0.01, 0.03) * scale, rng.uniform(0.0, 0.5))


@dataclass
class Route:
    """What a locomotion segment does beyond a plain walk or run (the defaults: nothing more).

    Each profile is a function of the time array t (s) of the segment."""
    speed: object = None      # t -> pace factor (0 = stepping in place, 1 = the gait's speed)
    spin: object = None       # t -> extra yaw rate (rad/s) that also turns the body while stepping in place
    direction: float = 0.0    # travel direction in the body frame: 0 forward, pi backward, +pi/2 to the left
    ground: object = None     # (path length, segment's total path length) (m) -> ground height (m, >= 0)
    crouch: float = 0.0       # pelvis lowered by this (m) with the trunk leaning forward
    kind: str | None = None   # segment label (default walk / run)
    # settle steps a foot further than this from the stance and slides a nearer one there: the base kinds
    # keep 0.02 m (a slide of up to 2 cm) so their training data stays reproducible; the others step.
    settle_tolerance: float = 1e-3


def locomotion(tl: Timeline, seconds: float, run: bool, gait: GaitParams | None = None, turns: int | None = None,
               route: Route | None = None):
    """Walk or run along a curved path with turns, starting and stopping in the neutral stance."""
    rng = tl.rng
    g = gait or random_gait(rng, run, tl.scale)
    route = route or Route(settle_tolerance=0.02)
    n = max(int(seconds * FPS), 3 * FPS)
    dt = 1.0 / FPS
    t = np.arange(n) * dt
    ramp_up, ramp_down = rng.uniform(0.8, 1.5), rng.uniform(0.8, 1.5)
    speed_profile = smoothstep(t / ramp_up) * smoothstep((t[-1] - 0.6 - t) / ramp_down)
    cadence_profile = smoothstep(t / 0.35) * smoothstep((t[-1] - 0.6 - t) / 0.5)
    stepping = cadence_profile  # 1 while the feet step, whatever the pace
    if route.speed is not None:
        pace = np.clip(route.speed(t), 0.0, None)
        speed_profile = speed_profile * pace
        # slower steps at a slower pace, but the feet keep stepping when the pace reaches zero
        cadence_profile = cadence_profile * (0.6 + 0.4 * np.minimum(pace, 1.25))
    # whole cycles, so the motion ends in the double support it started from
    cycles = max(1, round(g.cadence * cadence_profile.sum() * dt))
    cadence = cycles / (cadence_profile.sum() * dt)
    # slow gaits have double support; a run's duty drops below 0.5 (flight) only once at pace, so
    # runs also start and stop from the standing double support
    duty = 0.6 + (g.duty - 0.6) * speed_profile if g.duty < 0.5 else np.full(n, g.duty)
    stand_phase = 0.5 + (0.6 - 0.5) / 2 if g.duty < 0.5 else 0.5 + (g.duty - 0.5) / 2
    phase = stand_phase + np.concatenate([[0.0], np.cumsum(cadence * cadence_profile[:-1] * dt)])
    # slowly varying curvature plus a few sharp turns
    freqs = rng.uniform(0.03, 0.15, 3)
    offsets = rng.uniform(0, 2 * np.pi, 3)
    yaw_rate = g.turn_rate * np.sum(np.sin(2 * np.pi * freqs[None] * t[:, None] + offsets), axis=1) / 2
    turns = rng.integers(0, 3) if turns is None else turns
    for _ in range(turns):
        center, width = rng.uniform(0.2, 0.8) * t[-1], rng.uniform(0.8, 1.6)
        angle = rng.choice([-1, 1]) * rng.uniform(0.6, 1.8)
        bump = np.exp(-0.5 * ((t - center) / (width / 4)) ** 2)
        yaw_rate = yaw_rate + angle * bump / (bump.sum() * dt)
    yaw_rate = yaw_rate * speed_profile
    if route.spin is not None:
        yaw_rate = yaw_rate + route.spin(t) * stepping
    heading = tl.heading + np.concatenate([[0.0], np.cumsum(yaw_rate[:-1] * dt)])
    speed = g.speed * speed_profile
    step = speed * dt
    travel = heading + route.direction
    path = tl.base + np.concatenate([[np.zeros(2)], np.cumsum(
        np.stack([np.sin(travel[:-1]) * step[:-1], np.cos(travel[:-1]) * step[:-1]], 1), axis=0)])
    distance = np.concatenate([[0.0], np.cumsum(step[:-1])])
    total_distance = float(distance[-1])
    if route.ground is None:
        ground = lambda d: np.zeros_like(np.asarray(d, float))  # noqa: E731
    else:
        ground = lambda d: route.ground(np.asarray(d, float), total_distance)  # noqa: E731
    fwd_x, fwd_z = np.sin(route.direction), np.cos(route.direction)

    start_feet = tl.neutral_feet()
    in_stance = np.stack([np.mod(phase, 1.0) < duty, np.mod(phase + 0.5, 1.0) < duty], 1)
    in_stance[0] = True
    feet = np.zeros((n, 2, 3))
    feet_yaw = np.zeros((n, 2))
    for s in range(2):
        current, current_yaw = start_feet[s].copy(), tl.heading
        k = 0
        while k < n:
            if in_stance[k, s]:
                feet[k, s], feet_yaw[k, s] = current, current_yaw
                k += 1
                continue
            lift_off = k
            while k < n and not in_stance[k, s]:
                k += 1
            land = min(k, n - 1)
            # plant where the pelvis will be at mid-stance, beside the path
            half_stance = speed[land] * duty[land] / (2 * cadence * max(cadence_profile[land], 0.3))
            r = rot_y(heading[land])
            off = r @ np.array([tl.foot_offsets[s, 0] + half_stance * fwd_x, 0.0,
                                tl.foot_offsets[s, 1] + half_stance * fwd_z])
            target = np.array([path[land, 0] + off[0], float(ground(distance[land] + half_stance)),
                               path[land, 1] + off[2]])
            target_yaw = heading[land]
            span = land - lift_off + 1
            clearance = g.lift + 0.5 * abs(target[1] - current[1])  # a step up or down lifts the foot higher
            for i in range(lift_off, k):
                u = (i - lift_off + 1) / span
                w = smoothstep(u)
                feet[i, s] = current * (1 - w) + target * w
                feet[i, s, 1] = current[1] * (1 - w) + target[1] * w + clearance * np.sin(np.pi * u)
                feet_yaw[i, s] = current_yaw * (1 - w) + target_yaw * w
            current, current_yaw = target, target_yaw
    contact = in_stance.copy()

    # pelvis: follows the path, sways over the supporting foot, bobs twice per cycle
    cyc = 2 * np.pi * phase
    lateral = 0.02 * tl.scale * np.sin(cyc) * speed_profile * (1.0 if not run else 0.3)
    r_heading = rot_y(heading)
    sway = (r_heading @ np.array([1.0, 0.0, 0.0])) * lateral[:, None]
    pelvis_xz = path + sway[:, [0, 2]]
    bob_phase = 2 * cyc - (np.pi if run else 0.0)
    knee_bend = (0.06 if run else 0.0) * tl.scale * speed_profile
    pelvis_y = tl.stand_height - knee_bend - g.bob * speed_profile * (0.5 - 0.5 * np.cos(bob_phase))
    # backward and sideways steps lean less; a crouch leans forward (zero for a plain walk or run)
    crouch = route.crouch * stepping
    extra_lean = g.lean * speed_profile * (np.cos(route.direction) - 1.0) + 1.2 * crouch / tl.scale
    if route.ground is not None:  # the pelvis follows the terrain, smoothed over about a step
        kernel = np.exp(-0.5 * (np.arange(-12, 13) / 5.0) ** 2)
        lift = np.convolve(np.pad(ground(distance), 12, mode="edge"), kernel / kernel.sum(), mode="valid")
        pelvis_y = pelvis_y + lift
    if route.crouch:
        pelvis_y = pelvis_y - crouch
    pelvis_yaw_osc = -0.08 * np.cos(cyc) * speed_profile
    pelvis_angles = np.stack([g.lean * 0.5 * speed_profile + 0.5 * extra_lean, heading + pelvis_yaw_osc,
                              0.03 * np.sin(cyc) * speed_profile], 1)
    upper = tl.neutral_upper(n)
    swing = g.arm_swing * np.cos(cyc) * speed_profile
    upper[:, L_SHOULDER, 0] += swing
    upper[:, R_SHOULDER, 0] -= swing
    upper[:, L_ELBOW, 1] -= g.elbow * speed_profile + 0.15 * np.maximum(-swing, 0)
    upper[:, R_ELBOW, 1] += g.elbow * speed_profile + 0.15 * np.maximum(swing, 0)
    for j in SPINE:
        upper[:, j, 0] += g.lean * 0.17 * speed_profile + 0.17 * extra_lean
        upper[:, j, 1] += -pelvis_yaw_osc / 2.5  # thorax counter-rotates the pelvis
    upper[:, HEAD, 0] -= g.lean * 0.6 * speed_profile + 0.6 * extra_lean  # keep the gaze level
    tl.heading = float(heading[-1])
    tl.base = pelvis_xz[-1].copy()
    tl.add(route.kind or ("run" if run else "walk"), pelvis_xz, pelvis_y, pelvis_angles, feet, feet_yaw, contact,
           upper)
    settle(tl, feet[-1], route.settle_tolerance)


def pace_profile(rng: np.random.Generator, lo: float, hi: float, freqs=(0.08, 0.3)):
    """t -> a pace that wanders smoothly over [lo, hi] (reaching both ends within a few seconds)."""
    f, ph = rng.uniform(*freqs, 3), rng.uniform(0, 2 * np.pi, 3)
    return lambda t: lo + (hi - lo) * np.clip(
        0.5 + 0.9 * np.sin(2 * np.pi * f[None] * t[:, None] + ph).sum(1) / 3 * 1.5, 0.0, 1.0)


def bumps(t, centers, widths, heights):
    """Sum of smooth bumps, each integrating to its height over its width (s)."""
    out = np.zeros_like(t, dtype=np.float64)
    for c, w, h in zip(centers, widths, heights):
        b = np.exp(-0.5 * ((t - c) / (w / 4)) ** 2)
        out += h * b / (b.sum() / FPS)
    return out


def slow_gait(rng: np.random.Generator, scale: float, speed: tuple[float, float]) -> GaitParams:
    """A walking gait at a speed drawn from `speed` (m/s at full pace), without slow path curvature."""
    g = random_gait(rng, False, scale)
    v = rng.uniform(*speed) * scale
    return replace(g, speed=v, cadence=0.75 + 0.17 * v / scale + rng.uniform(-0.05, 0.05), turn_rate=0.0)


def stair_ground(rng: np.random.Generator, scale: float):
    """Up a flight of stairs, across a landing, down again to the floor before the segment ends."""
    riser, tread = rng.uniform(0.13, 0.18) * scale, rng.uniform(0.28, 0.34) * scale
    start = rng.uniform(0.8, 1.4)

    def ground(d, total):
        steps = max(0, min(8, int((total / 2 - start - 0.5) / tread)))
        up = np.clip(np.floor((d - start) / tread) + 1, 0, steps)
        down_from = total - 1.2 - steps * tread  # the last 1.2 m are level again
        down = np.clip(np.floor((d - down_from) / tread) + 1, 0, steps)
        return riser * np.maximum(up - down, 0)
    return ground


def slope_ground(rng: np.random.Generator):
    """A ramp up at a constant grade, level ground on top, a ramp down to the floor."""
    grade, start = rng.uniform(0.06, 0.15), rng.uniform(0.8, 1.4)

    def ground(d, total):
        top = grade * max(0.0, (total - 2.4 - start) / 2 * 0.8)
        return np.clip(np.minimum(grade * (d - start), grade * (total - 1.2 - d)), 0.0, top)
    return ground


def walk_varied(tl: Timeline, seconds: float):
    """Walks with pace changes, stretches of stepping in place, turns, and stops in between."""
    rng = tl.rng
    legs = int(rng.integers(2, 4))
    for leg in range(legs):
        n = max(seconds / legs, 4.0)
        gait = replace(slow_gait(rng, tl.scale, (0.8, 1.3)), turn_rate=float(rng.uniform(0.0, 0.5)))
        pace = pace_profile(rng, 0.3, 1.45)
        if rng.random() < 0.5:  # slow down to stepping in place for a while, then walk on
            c, w = rng.uniform(0.3, 0.7) * n, rng.uniform(1.5, 3.0)
            pace = (lambda p, c, w: lambda t: p(t) * (1 - smoothstep(1 - np.abs(t - c) / (w / 2))))(pace, c, w)
        locomotion(tl, n, False, gait, route=Route(speed=pace, kind="walk_varied"))
        if leg < legs - 1:
            idle(tl, float(rng.uniform(0.6, 2.0)))


def spins(rng: np.random.Generator, seconds: float, count: int, angle: tuple[float, float],
          width: tuple[float, float], alternate: bool = False):
    """t -> yaw rate of `count` turns spread over the segment (each `angle` rad over `width` s)."""
    centers = np.sort(rng.uniform(0.2, 0.8, count)) * seconds
    signs = rng.choice([-1, 1], count) if not alternate else rng.choice([-1, 1]) * (-1) ** np.arange(count)
    heights = signs * rng.uniform(*angle, count)
    widths = rng.uniform(*width, count)
    return (lambda t: bumps(t, centers, widths, heights)), centers, widths


def locomotion_kind(tl: Timeline, kind: str, seconds: float):
    rng = tl.rng
    scale = tl.scale
    seconds = max(seconds, 4.0)
    if kind == "walk_varied":
        walk_varied(tl, seconds)
    elif kind == "march":  # knees up: a low swing would be slower than the contact label's threshold
        g = replace(slow_gait(rng, scale, (0.8, 1.2)), lift=float(rng.uniform(0.1, 0.16)) * scale)
        locomotion(tl, seconds, False, g, turns=0, route=Route(speed=lambda t: np.zeros_like(t), kind="march"))
    elif kind == "turn":  # slow walking with turns on the spot (the pace drops while turning)
        spin, centers, widths = spins(rng, seconds, int(rng.integers(1, 4)), (np.pi / 2, np.pi), (1.2, 2.2))
        base = pace_profile(rng, 0.3, 0.9)
        pace = lambda t: base(t) * (1 - 0.9 * np.clip(bumps(t, centers, widths, np.ones(len(centers)))  # noqa: E731
                                                      * widths.min() / 2.5, 0, 1))
        locomotion(tl, seconds, False, slow_gait(rng, scale, (0.8, 1.3)), turns=0,
                   route=Route(speed=pace, spin=spin, kind="turn"))
    elif kind == "backward":
        locomotion(tl, seconds, False, slow_gait(rng, scale, (0.4, 0.9)), turns=0,
                   route=Route(speed=pace_profile(rng, 0.5, 1.0), direction=np.pi, kind="backward"))
    elif kind == "sidestep":
        side = float(rng.choice([-1, 1])) * np.pi / 2
        locomotion(tl, seconds, False, slow_gait(rng, scale, (0.25, 0.5)), turns=0,
                   route=Route(speed=pace_profile(rng, 0.5, 1.0), direction=side, kind="sidestep"))
    elif kind == "stairs":
        locomotion(tl, max(seconds, 8.0), False, slow_gait(rng, scale, (0.5, 0.8)), turns=0,
                   route=Route(ground=stair_ground(rng, scale), kind="stairs"))
    elif kind == "crouch_walk":
        locomotion(tl, seconds, False, slow_gait(rng, scale, (0.5, 0.9)),
                   route=Route(speed=pace_profile(rng, 0.5, 1.0), crouch=float(rng.uniform(0.12, 0.25)) * scale,
                               kind="crouch_walk"))
    elif kind == "slope":
        locomotion(tl, max(seconds, 8.0), False, slow_gait(rng, scale, (0.7, 1.2)), turns=0,
                   route=Route(speed=pace_profile(rng, 0.6, 1.2), ground=slope_ground(rng), kind="slope"))
    elif kind == "zigzag":
        spin, _, _ = spins(rng, seconds, max(2, int(seconds / 2.0)), (0.5, 1.3), (0.6, 1.0), alternate=True)
        locomotion(tl, seconds, False, slow_gait(rng, scale, (0.9, 1.5)), turns=0,
                   route=Route(speed=pace_profile(rng, 0.5, 1.2), spin=spin, kind="zigzag"))
    else:  # wander: short legs in any direction (diagonals too), turns on the spot, pauses
        end = sum(len(c["pelvis_y"]) for c in tl.chunks) / FPS + seconds
        while sum(len(c["pelvis_y"]) for c in tl.chunks) / FPS < end:
            leg = float(rng.uniform(3.0, 6.0))
            direction = float(rng.choice([0.0, 0.0, np.pi / 4, -np.pi / 4, 3 * np.pi / 4, -3 * np.pi / 4, np.pi]))
            spin, _, _ = spins(rng, leg, int(rng.integers(0, 2)), (0.4, 1.6), (1.0, 2.0))
            speed = (0.6, 1.3) if direction == 0.0 else (0.35, 0.7)
            locomotion(tl, leg, False, slow_gait(rng, scale, speed), turns=0,
                       route=Route(speed=pace_profile(rng, 0.2, 1.0), spin=spin, direction=direction, kind="wander"))
            if rng.random() < 0.5:
                idle(tl, float(rng.uniform(0.4, 1.5)))


def settle(tl: Timeline, feet_now: np.ndarray, tolerance: float = 0.02):
    """Step the feet, one at a time, back into the neutral stance around their midpoint."""
    mid = feet_now[:, [0, 2]].mean(axis=0)
    rest_mid = tl.foot_offsets.mean(axis=0)
    r = rot_y(tl.heading)
    off = r @ np.array([rest_mid[0], 0.0, rest_mid[1]])
    base = mid - off[[0, 2]]
    target = tl.neutral_feet(base)
    order = np.argsort(-np.linalg.norm(feet_now - target, axis=1))
    current = feet_now.copy()
    start_base = tl.base.copy()
    for s in order:
        if np.linalg.norm(current[s] - target[s]) < tolerance:
            continue
        n = int(0.45 * FPS)
        u = (np.arange(n) + 1) / n
        w = smoothstep(u)
        feet = np.tile(current, (n, 1, 1))
        feet[:, s] = current[s] * (1 - w[:, None]) + target[s] * w[:, None]
        feet[:, s, 1] = 0.05 * tl.scale * np.sin(np.pi * u)
        contact = np.ones((n, 2), bool)
        contact[:-1, s] = False
        moved_base = tl.base + (base - start_base) * 0.5 * w[:, None]
        tl.add("settle", moved_base, np.full(n, tl.stand_height), np.tile([0.0, tl.heading, 0.0], (n, 1)),
               feet, np.tile(tl.foot_yaws(), (n, 1)), contact, tl.neutral_upper(n))
        tl.base = moved_base[-1].copy()
        current[s] = target[s]
    tl.base = base
    n = 6
    tl.add("settle", np.tile(base, (n, 1)), np.full(n, tl.stand_height), np.tile([0.0, tl.heading, 0.0], (n, 1)),
           np.tile(target, (n, 1, 1)), np.tile(tl.foot_yaws(), (n, 1)), np.ones((n, 2), bool), tl.neutral_upper(n))


def idle(tl: Timeline, seconds: float):
    """Standing with postural sway, weight shifts and small head and arm movements."""
    rng = tl.rng
    n = int(seconds * FPS)
    t = np.arange(n) / FPS
    def wander(amplitude, lo=0.05, hi=0.4):
        f = rng.uniform(lo, hi, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        return amplitude * np.sin(2 * np.pi * f[None] * t[:, None] + ph).sum(1) / 3
    delta = np.stack([wander(0.03 * tl.scale), wander(0.015 * tl.scale)], 1)
    upper = np.zeros((n, N_JOINTS, 3))
    upper[:, HEAD, 1] = wander(0.5, 0.05, 0.3)
    upper[:, HEAD, 0] = wander(0.15)
    upper[:, NECK, 1] = wander(0.15)
    for j in SPINE:
        upper[:, j, 0] = wander(0.04)
    upper[:, L_SHOULDER, 0] = wander(0.12)
    upper[:, R_SHOULDER, 0] = wander(0.12)
    upper[:, L_ELBOW, 1] = -np.abs(wander(0.4))
    upper[:, R_ELBOW, 1] = np.abs(wander(0.4))
    tl.static_segment("idle", n, pelvis_delta=delta, pelvis_y_delta=wander(0.01 * tl.scale),
                      pelvis_angle_delta=np.stack([wander(0.03), wander(0.1), wander(0.03)], 1),
                      upper_delta=upper, ramp=15)


def squat(tl: Timeline, reps: int):
    rng = tl.rng
    period = rng.uniform(1.8, 3.0)
    depth = rng.uniform(0.25, 0.45) * tl.scale
    n = int(reps * period * FPS) + 20
    t = np.arange(n) / FPS
    down = np.clip(0.5 - 0.5 * np.cos(2 * np.pi * np.clip(t - 0.3, 0, reps * period) / period), 0, 1)
    upper = np.zeros((n, N_JOINTS, 3))
    arms_forward = rng.random() < 0.6
    for j in SPINE:
        upper[:, j, 0] = 0.12 * down
    upper[:, HEAD, 0] = -0.25 * down
    if arms_forward:
        upper[:, L_SHOULDER, 0] = -1.3 * down
        upper[:, R_SHOULDER, 0] = -1.3 * down
    tl.static_segment("squat", n, pelvis_delta=np.stack([np.zeros(n), -0.18 * tl.scale * down], 1),
                      pelvis_y_delta=-depth * down,
                      pelvis_angle_delta=np.stack([0.5 * down, np.zeros(n), np.zeros(n)], 1),
                      upper_delta=upper, ramp=6)


def sit_stand(tl: Timeline, reps: int):
    """Sit down on a chair behind, stay, stand up; torso leans forward over the feet in both moves."""
    rng = tl.rng
    for _ in range(reps):
        move, stay = rng.uniform(1.2, 2.0), rng.uniform(1.0, 3.0)
        n = int((2 * move + stay) * FPS) + 10
        t = np.arange(n) / FPS
        down = smoothstep(t / move) * smoothstep((t[-1] - t) / move)
        transit = np.sin(np.pi * np.clip(t / move, 0, 1)) + np.sin(np.pi * np.clip((t[-1] - t) / move, 0, 1))
        transit = np.where((t > move) & (t < t[-1] - move), 0, transit)
        chair = rng.uniform(0.42, 0.5) * tl.scale
        drop = tl.stand_height - chair - 0.03 * tl.scale
        upper = np.zeros((n, N_JOINTS, 3))
        for j in SPINE:
            upper[:, j, 0] = 0.15 * transit
        upper[:, HEAD, 0] = -0.2 * transit
        upper[:, L_SHOULDER, 0] = -0.4 * transit - 0.2 * down
        upper[:, R_SHOULDER, 0] = -0.4 * transit - 0.2 * down
        upper[:, L_ELBOW, 1] = -0.6 * down
        upper[:, R_ELBOW, 1] = 0.6 * down
        tl.static_segment("sit_stand", n, pelvis_delta=np.stack([np.zeros(n), -0.38 * tl.scale * down], 1),
                          pelvis_y_delta=-drop * down,
                          pelvis_angle_delta=np.stack([0.55 * transit - 0.1 * down, np.zeros(n), np.zeros(n)], 1),
                          upper_delta=upper, ramp=3)


def arm_motion(tl: Timeline, kind: str, seconds: float):
    """Upper-body actions with the feet planted: wave, box, reach."""
    rng = tl.rng
    n = int(seconds * FPS)
    t = np.arange(n) / FPS
    upper = np.zeros((n, N_JOINTS, 3))
    pelvis_y = np.zeros(n)
    pelvis_angles = np.zeros((n, 3))
    delta = np.zeros((n, 2))
    if kind == "wave":
        side = rng.integers(0, 2)
        both = rng.random() < 0.3
        f = rng.uniform(1.2, 2.5)
        arm = np.zeros((n, 3))
        arm[:, 2] = -ARM_DOWN + rng.uniform(0.6, 1.2)  # raise the arm from the side
        arm[:, 0] = -0.3
        elbow = np.zeros((n, 3))
        elbow[:, 1] = -rng.uniform(0.8, 1.5)
        elbow[:, 2] = 0.5 * np.sin(2 * np.pi * f * t)  # forearm sways side to side
        arm[:, 1] = 0.15 * np.sin(2 * np.pi * f * t)
        for s in ([0, 1] if both else [side]):
            shoulder, el = (L_SHOULDER, L_ELBOW) if s == 0 else (R_SHOULDER, R_ELBOW)
            upper[:, shoulder] = arm if s == 0 else mirror_angles(arm)
            upper[:, el] = elbow if s == 0 else mirror_angles(elbow)
        upper[:, HEAD, 1] = 0.2 * np.sin(0.3 * t)
    elif kind == "box":
        guard_l = np.array([-1.1, 0.0, 0.25])
        guard_el = np.array([0.0, -2.0, 0.0])
        upper[:, L_SHOULDER] = guard_l
        upper[:, R_SHOULDER] = mirror_angles(guard_l)
        upper[:, L_ELBOW] = guard_el
        upper[:, R_ELBOW] = mirror_angles(guard_el)
        bounce_f = rng.uniform(1.5, 2.5)
        pelvis_y = -0.03 * tl.scale - 0.015 * tl.scale * (0.5 + 0.5 * np.cos(2 * np.pi * bounce_f * t))
        k = 0.5
        while k < seconds - 0.8:
            s = rng.integers(0, 2)
            dur = rng.uniform(0.25, 0.4)
            p = np.clip((t - k) / dur, 0, 1)
            extend = np.sin(np.pi * p)
            shoulder, el = (L_SHOULDER, L_ELBOW) if s == 0 else (R_SHOULDER, R_ELBOW)
            sign = 1 if s == 0 else -1
            upper[:, shoulder, 0] += -0.4 * extend
            upper[:, el, 1] += sign * 1.8 * extend
            for j in SPINE:
                upper[:, j, 1] += sign * -0.12 * extend
            pelvis_angles[:, 1] += sign * -0.15 * extend
            k += dur + rng.uniform(0.1, 0.6)
        for j in SPINE:
            upper[:, j, 0] += 0.06
    else:  # reach
        k = 0.3
        while k < seconds - 1.5:
            s = rng.integers(0, 2)
            dur = rng.uniform(1.2, 2.2)
            p = np.clip((t - k) / dur, 0, 1)
            hold = np.sin(np.pi * p) ** 2
            flex = rng.uniform(-2.6, 0.3)     # forward (negative) up to overhead
            raise_ = rng.uniform(-0.2, 1.2)
            twist = rng.uniform(-0.6, 0.6)
            arm = np.array([flex, twist, raise_])
            shoulder, el = (L_SHOULDER, L_ELBOW) if s == 0 else (R_SHOULDER, R_ELBOW)
            upper[:, shoulder] += hold[:, None] * (arm if s == 0 else mirror_angles(arm))
            sign = 1 if s == 0 else -1
            upper[:, el, 1] += sign * -0.1 * hold
            bend = max(0.0, -flex - 0.5) * 0.3 if flex > -1.6 else 0.0
            low = rng.random() < 0.3
            for j in SPINE:
                upper[:, j, 0] += (bend + (0.2 if low else 0.0)) * hold
                upper[:, j, 1] += sign * 0.1 * hold
            if low:
                pelvis_y += -0.15 * tl.scale * hold
                pelvis_angles[:, 0] += 0.4 * hold
                delta[:, 1] += -0.1 * tl.scale * hold
            k += dur + rng.uniform(0.0, 0.6)
    tl.static_segment(kind, n, pelvis_delta=delta, pelvis_y_delta=pelvis_y, pelvis_angle_delta=pelvis_angles,
                      upper_delta=upper, ramp=9)


def jumping_jacks(tl: Timeline, reps: int):
    """Hop feet apart with the arms overhead, hop back together: a flight phase every half cycle."""
    rng = tl.rng
    half = rng.uniform(0.45, 0.65)
    flight = rng.uniform(0.18, 0.26)
    spread = rng.uniform(0.18, 0.28) * tl.scale
    hop = rng.uniform(0.04, 0.09) * tl.scale
    r = rot_y(tl.heading)
    lateral = r @ np.array([1.0, 0.0, 0.0])
    together = tl.neutral_feet()
    apart = together + np.array([[1.0], [-1.0]]) * lateral * spread
    chunks = []
    state = 0  # 0 together, 1 apart
    for _ in range(2 * reps):
        n_half = int(half * FPS)
        n_fly = int(flight * FPS)
        u = np.arange(n_half) / n_half
        src, dst = (together, apart) if state == 0 else (apart, together)
        fly = u < n_fly / n_half
        w = smoothstep(np.clip(u / (n_fly / n_half), 0, 1))
        feet = src[None] * (1 - w[:, None, None]) + dst[None] * w[:, None, None]
        feet[:, :, 1] = np.where(fly, 0.03 * tl.scale * np.sin(np.pi * np.clip(u * n_half / n_fly, 0, 1)), 0.0)[:, None]
        y = np.where(fly, hop * np.sin(np.pi * np.clip(u * n_half / n_fly, 0, 1)), -0.04 * tl.scale * np.sin(
            np.pi * np.clip((u - n_fly / n_half) / (1 - n_fly / n_half), 0, 1)))
        arms = (w if state == 0 else 1 - w)
        contact = np.stack([~fly, ~fly], 1)
        contact[0] = True
        chunks.append((feet, y, arms, contact))
        state = 1 - state
    feet = np.concatenate([c[0] for c in chunks])
    n = len(feet)
    y = tl.stand_height + np.concatenate([c[1] for c in chunks])
    arms = np.concatenate([c[2] for c in chunks])
    contact = np.concatenate([c[3] for c in chunks])
    upper = tl.neutral_upper(n)
    upper[:, L_SHOULDER, 2] = ARM_DOWN + arms * (2.9 - 0.2)
    upper[:, R_SHOULDER, 2] = -(ARM_DOWN + arms * (2.9 - 0.2))
    upper[:, L_ELBOW, 1] = -0.15 - 0.2 * arms
    upper[:, R_ELBOW, 1] = 0.15 + 0.2 * arms
    tl.add("jumping_jacks", np.tile(tl.base, (n, 1)), y, np.tile([0.0, tl.heading, 0.0], (n, 1)), feet,
           np.tile(tl.foot_yaws(), (n, 1)), contact, upper)
    tl.static_segment("idle", 8)


def lunge(tl: Timeline, reps: int):
    """Step one foot forward, sink, rise, step back."""
    rng = tl.rng
    for _ in range(reps):
        s = int(rng.integers(0, 2))
        length = rng.uniform(0.45, 0.7) * tl.scale
        depth = rng.uniform(0.2, 0.35) * tl.scale
        r = rot_y(tl.heading)
        fwd = r @ np.array([0.0, 0.0, 1.0])
        home = tl.neutral_feet()
        out = home.copy()
        out[s] = home[s] + fwd * length
        n_step, n_down = int(0.5 * FPS), int(rng.uniform(1.0, 1.8) * FPS)
        u = (np.arange(n_step) + 1) / n_step
        w = smoothstep(u)
        pieces = []
        for a, b, base_w in ((home, out, w), (out, home, 1 - w)):
            feet = a[None] * (1 - w[:, None, None]) + b[None] * w[:, None, None]
            feet[:, :, 1] = 0
            feet[:, s, 1] = 0.06 * tl.scale * np.sin(np.pi * u)
            contact = np.ones((n_step, 2), bool)
            contact[:-1, s] = False
            xz = tl.base + (fwd[[0, 2]] * length * 0.45)[None] * base_w[:, None]
            pieces.append((feet, contact, xz, np.zeros(n_step), np.zeros(n_step)))
            if a is home:
                down = np.sin(np.pi * np.arange(n_down) / (n_down - 1))
                feet_d = np.tile(out, (n_down, 1, 1))
                xz_d = np.tile(tl.base + fwd[[0, 2]] * length * 0.45, (n_down, 1))
                pieces.append((feet_d, np.ones((n_down, 2), bool), xz_d, -depth * down, 0.25 * down))
        feet = np.concatenate([p[0] for p in pieces])
        contact = np.concatenate([p[1] for p in pieces])
        xz = np.concatenate([p[2] for p in pieces])
        y = tl.stand_height + np.concatenate([p[3] for p in pieces])
        lean = np.concatenate([p[4] for p in pieces])
        n = len(feet)
        upper = tl.neutral_upper(n)
        for j in SPINE:
            upper[:, j, 0] += 0.05 * lean
        tl.add("lunge", xz, y, np.stack([-0.3 * lean, np.full(n, tl.heading), np.zeros(n)], 1), feet,
               np.tile(tl.foot_yaws(), (n, 1)), contact, upper)
    tl.static_segment("idle", 8)


def run_kind(tl: Timeline, kind: str, seconds: float):
    """Append one segment (or a few repetitions) of a kind to the timeline."""
    if kind == "walk":
        locomotion(tl, seconds, run=False)
    elif kind == "run":
        locomotion(tl, seconds, run=True)
    elif kind == "jumping_jacks":
        jumping_jacks(tl, max(1, int(seconds / 1.1)))
    elif kind == "squat":
        squat(tl, max(1, int(seconds / 2.4)))
    elif kind == "lunge":
        lunge(tl, max(1, int(seconds / 3.2)))
    elif kind in ("wave", "box", "reach"):
        arm_motion(tl, kind, seconds)
    elif kind == "sit_stand":
        sit_stand(tl, max(1, int(seconds / 5.0)))
    elif kind == "idle":
        idle(tl, seconds)
    elif kind in LOCOMOTION_KINDS:
        locomotion_kind(tl, kind, seconds)
    else:
        raise ValueError(f"unknown motion kind {kind!r}; expected one of {', '.join(KINDS)}")


MIXED_WEIGHTS = {"walk": 0.3, "run": 0.1, "jumping_jacks": 0.06, "squat": 0.08, "lunge": 0.06, "wave": 0.06,
                 "box": 0.07, "reach": 0.08, "sit_stand": 0.07, "idle": 0.12}


def generate(kind: str, seconds: float, seed: int, height_m: float | None = None,
             skeleton: Skeleton | None = None) -> Motion:
    """A motion of about `seconds` (at least that long), deterministic for (kind, seconds, seed, body)."""
    if kind not in KINDS:
        raise ValueError(f"unknown motion kind {kind!r}; expected one of {', '.join(KINDS)}")
    rng = np.random.default_rng(seed)
    if skeleton is None:
        height_m = float(rng.uniform(1.55, 1.95)) if height_m is None else height_m
        skeleton = scaled_skeleton(height_m)
    tl = Timeline(skeleton, rng)
    tl.heading = float(rng.uniform(-np.pi, np.pi))
    tl.static_segment("idle", int(0.5 * FPS))
    total = lambda: sum(len(c["pelvis_y"]) for c in tl.chunks) / FPS  # noqa: E731
    if kind == "mixed":
        names = list(MIXED_WEIGHTS)
        probs = np.array([MIXED_WEIGHTS[k] for k in names])
        probs /= probs.sum()
        while total() < seconds:
            k = str(rng.choice(names, p=probs))
            run_kind(tl, k, min(float(rng.uniform(4.0, 12.0)), max(seconds - total(), 3.0)) if k not in ("walk", "run")
                     else float(rng.uniform(6.0, 16.0)))
    else:
        while total() < seconds:
            run_kind(tl, kind, max(seconds - total(), 3.0))
    return tl.finalize()
