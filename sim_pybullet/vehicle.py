"""Racecar-style Ackermann vehicle: pybullet_data's racecar URDF scaled to a passenger car.

The URDF is read from pybullet_data and adapted once per process (see ``racecar_urdf``):
- the chassis gets a box collision shape (the original has none, so rays and other cars pass
  through it) and its centre of mass is moved to mid-wheelbase (the original puts it on the
  rear axle, which unloads the front wheels);
- masses are set in kg for a passenger car, because ``globalScaling`` scales geometry, not mass;
- the right steering hinge, declared ``continuous``, becomes ``revolute`` like the left one, and
  both are clamped by the command limits anyway;
- the small sensor boxes lose their collision shapes (they sit inside the body box).
Wheels keep their primitive cylinders: primitive shapes keep ``rayTestBatch`` fast.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pybullet as p
import pybullet_data

from .state import Command, EgoState, VehicleLimits

URDF_WHEELBASE_M = 0.325  # racecar.urdf: rear axle at x=0, steering hinges at x=0.325
URDF_TRACK_M = 0.2  # hinges and rear wheels at y=+-0.1
URDF_WHEEL_RADIUS_M = 0.05
URDF_AXLE_HEIGHT_M = 0.05  # base_link_joint: chassis 0.05 above base_link (ground level)
# Body box in URDF units, chassis frame: centre and size.
URDF_BODY_CENTRE = (0.1625, 0.0, 0.0625)
URDF_BODY_SIZE = (0.5625, 0.29, 0.155)  # 4.5 x 2.32 x 1.24 m at scale 8: covers the wheels

WHEEL_JOINTS = ("left_rear_wheel_joint", "right_rear_wheel_joint",
                "left_front_wheel_joint", "right_front_wheel_joint")
STEER_JOINTS = ("left_steering_hinge_joint", "right_steering_hinge_joint")


@dataclass(frozen=True, kw_only=True)
class VehicleParams(VehicleLimits):
    """The simulated racecar: its ``VehicleLimits`` (command limits, and the geometry, which
    follows from ``scale``) plus the masses and actuator strengths PyBullet needs.

    scale: ``globalScaling`` of racecar.urdf; 8 gives a 2.6 m wheelbase, a 1.6 m track and a
    4.5 x 2.32 m body box (the scaled wheels stick out of a 1.84 m body; the box covers them).
    """

    wheelbase_m: float = field(init=False)
    length_m: float = field(init=False)
    width_m: float = field(init=False)
    centre_offset_m: float = field(init=False)  # rear axle (the state's reference) to body centre
    scale: float = 8.0
    chassis_mass_kg: float = 1300.0
    wheel_mass_kg: float = 20.0
    wheel_torque_nm: float = 1200.0  # per wheel; traction limit ~ 0.9 * m * g / 4 * r
    steer_force_nm: float = 5000.0
    tyre_friction: float = 1.0

    def __post_init__(self) -> None:
        for name in ("scale", "chassis_mass_kg", "wheel_mass_kg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"VehicleParams.{name} must be > 0, got {getattr(self, name)}")
        object.__setattr__(self, "wheelbase_m", URDF_WHEELBASE_M * self.scale)
        object.__setattr__(self, "length_m", URDF_BODY_SIZE[0] * self.scale)
        object.__setattr__(self, "width_m", URDF_BODY_SIZE[1] * self.scale)
        object.__setattr__(self, "centre_offset_m", URDF_BODY_CENTRE[0] * self.scale)
        super().__post_init__()

    @property
    def track_m(self) -> float:
        return URDF_TRACK_M * self.scale

    @property
    def wheel_radius_m(self) -> float:
        return URDF_WHEEL_RADIUS_M * self.scale

    @property
    def height_m(self) -> float:
        """Roof height above the ground."""
        return (URDF_AXLE_HEIGHT_M + URDF_BODY_CENTRE[2] + URDF_BODY_SIZE[2] / 2) * self.scale

    def footprint(self, x_m: float, y_m: float, phi_rad: float) -> np.ndarray:
        """Corners of the body rectangle in the world, (4, 2), counter-clockwise."""
        c, s = np.cos(phi_rad), np.sin(phi_rad)
        hl, hw = self.length_m / 2, self.width_m / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]]) + [self.centre_offset_m, 0]
        return np.array([x_m, y_m]) + local @ np.array([[c, s], [-s, c]])


def _set_mass(link: ET.Element, mass: float) -> None:
    inertial = link.find("inertial")
    inertial.find("mass").set("value", f"{mass:g}")


@lru_cache(maxsize=4)
def racecar_urdf(chassis_mass_kg: float, wheel_mass_kg: float) -> str:
    """Path of the adapted racecar URDF (written once, atomically, to the temp directory)."""
    src_dir = os.path.join(pybullet_data.getDataPath(), "racecar")
    tree = ET.parse(os.path.join(src_dir, "racecar.urdf"))
    robot = tree.getroot()
    for mesh in robot.iter("mesh"):
        mesh.set("filename", os.path.join(src_dir, mesh.get("filename")))
    links = {link.get("name"): link for link in robot.findall("link")}
    for name, link in links.items():
        if name in ("laser", "zed_camera_link"):
            for col in link.findall("collision"):
                link.remove(col)
    chassis = links["chassis"]
    chassis.find("inertial/origin").set("xyz", " ".join(f"{v:g}" for v in URDF_BODY_CENTRE))
    _set_mass(chassis, chassis_mass_kg)
    col = ET.SubElement(chassis, "collision")
    ET.SubElement(col, "origin", rpy="0 0 0", xyz=" ".join(f"{v:g}" for v in URDF_BODY_CENTRE))
    ET.SubElement(ET.SubElement(col, "geometry"), "box", size=" ".join(f"{v:g}" for v in URDF_BODY_SIZE))
    for name in ("left_rear_wheel", "right_rear_wheel", "left_front_wheel", "right_front_wheel"):
        _set_mass(links[name], wheel_mass_kg)
    for name in ("left_steering_hinge", "right_steering_hinge"):
        _set_mass(links[name], 2.0)
    for name in ("base_link", "chassis_inertia"):
        _set_mass(links[name], 1.0)
    for joint in robot.findall("joint"):
        if joint.get("name") == "right_steering_hinge_joint":
            joint.set("type", "revolute")
    text = ET.tostring(robot, encoding="unicode")
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"sim_pybullet_racecar_{digest}.urdf")
    if not os.path.exists(path):
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    return path


class Vehicle:
    """One racecar in a PyBullet client, commanded by ``(v_cmd, delta_cmd)``.

    Commands are clamped to the speed and steering limits; between control ticks the internal
    targets move toward the command at most at the acceleration and steering-rate limits, every
    physics substep. Wheels are velocity-controlled at their kinematic rolling speeds and the
    front hinges position-controlled with Ackermann geometry.
    """

    def __init__(self, client: int, params: VehicleParams, state: EgoState, name: str = "car"):
        self.client = client
        self.params = params
        self.name = name
        path = racecar_urdf(params.chassis_mass_kg, params.wheel_mass_kg)
        self.body_id = p.loadURDF(path, [state.x_m, state.y_m, 0.0],
                                  p.getQuaternionFromEuler([0, 0, state.phi_rad]),
                                  globalScaling=params.scale, physicsClientId=client)
        joints = {p.getJointInfo(self.body_id, j, physicsClientId=client)[1].decode(): j
                  for j in range(p.getNumJoints(self.body_id, physicsClientId=client))}
        self._wheels = [joints[n] for n in WHEEL_JOINTS]
        self._steer = [joints[n] for n in STEER_JOINTS]
        # PyBullet's default damping (0.04) brakes wheels spinning at tens of rad/s and its
        # default contact makes the wheels hop, both costing speed and yaw rate (see
        # docs/experiments/). Massless-looking links get an inertia so the solver stays stable.
        for j in range(-1, len(joints)):
            p.changeDynamics(self.body_id, j, linearDamping=0.0, angularDamping=0.0,
                             physicsClientId=client)
        for j in [joints[n] for n in STEER_JOINTS] + [-1, joints["chassis_inertia_joint"]]:
            p.changeDynamics(self.body_id, j, localInertiaDiagonal=[0.5, 0.5, 0.5],
                             physicsClientId=client)
        for j in self._wheels:
            p.changeDynamics(self.body_id, j, lateralFriction=params.tyre_friction,
                             rollingFriction=0.0, spinningFriction=0.0,
                             contactStiffness=3e5, contactDamping=1e4, physicsClientId=client)
        # Unpowered joints keep PyBullet's default velocity motor; switch it off for all joints.
        others = [j for j in joints.values() if j not in self._wheels + self._steer]
        if others:
            p.setJointMotorControlArray(self.body_id, others, p.VELOCITY_CONTROL,
                                        forces=[0.0] * len(others), physicsClientId=client)
        self._v_target = 0.0
        self._delta_target = 0.0
        self._command = Command(0.0, 0.0)
        self.reset(state)

    # -- commands ---------------------------------------------------------------------------
    def clamp(self, command: Command) -> Command:
        """The command limited to the speed and steering range."""
        pr = self.params
        return Command(float(np.clip(command.v_mps, pr.min_speed_mps, pr.max_speed_mps)),
                       float(np.clip(command.delta_rad, -pr.max_steer_rad, pr.max_steer_rad)))

    def set_command(self, command: Command) -> None:
        if not (np.isfinite(command.v_mps) and np.isfinite(command.delta_rad)):
            raise ValueError(f"{self.name}: non-finite command {command}")
        self._command = self.clamp(command)

    @property
    def command(self) -> Command:
        return self._command

    def apply(self, dt_s: float) -> None:
        """Move the internal targets one physics substep toward the command, set the motors."""
        v_old, d_old = self._v_target, self._delta_target
        cmd = self._command
        dv = cmd.v_mps - v_old
        dd = cmd.delta_rad - d_old
        if dv == 0.0 and dd == 0.0:  # on target: the motors keep their targets (the common case)
            return
        pr = self.params
        self._v_target += min(max(dv, -pr.max_decel_mps2 * dt_s), pr.max_accel_mps2 * dt_s)
        step = pr.max_steer_rate_radps * dt_s
        self._delta_target += min(max(dd, -step), step)
        if self._v_target != v_old or self._delta_target != d_old:  # motors keep their targets
            self._set_motors(self._v_target, self._delta_target)

    def _set_motors(self, v: float, delta: float) -> None:
        pr = self.params
        L, w, r = pr.wheelbase_m, pr.track_m, pr.wheel_radius_m
        tan_d = np.tan(delta)
        yaw_rate = v * tan_d / L
        # Ackermann: each front wheel points at the common turning centre.
        steer_l = np.arctan2(L * tan_d, L - 0.5 * w * tan_d)
        steer_r = np.arctan2(L * tan_d, L + 0.5 * w * tan_d)
        speeds = np.array([v - yaw_rate * w / 2, v + yaw_rate * w / 2,
                           np.hypot(v - yaw_rate * w / 2, yaw_rate * L) * np.sign(v),
                           np.hypot(v + yaw_rate * w / 2, yaw_rate * L) * np.sign(v)]) / r
        p.setJointMotorControlArray(self.body_id, self._wheels, p.VELOCITY_CONTROL,
                                    targetVelocities=speeds.tolist(),
                                    forces=[pr.wheel_torque_nm] * 4, physicsClientId=self.client)
        p.setJointMotorControlArray(self.body_id, self._steer, p.POSITION_CONTROL,
                                    targetPositions=[float(steer_l), float(steer_r)],
                                    forces=[pr.steer_force_nm] * 2, physicsClientId=self.client)

    # -- state ------------------------------------------------------------------------------
    def reset(self, state: EgoState) -> None:
        """Place the car at ``state`` (rear axle on the ground), moving at ``state.v_mps``."""
        c = self.client
        pr = self.params
        quat = p.getQuaternionFromEuler([0, 0, state.phi_rad])
        p.resetBasePositionAndOrientation(self.body_id, [state.x_m, state.y_m, 0.0], quat,
                                          physicsClientId=c)
        v = state.v_mps
        p.resetBaseVelocity(self.body_id, [v * np.cos(state.phi_rad), v * np.sin(state.phi_rad), 0],
                            [0, 0, 0], physicsClientId=c)
        for j in self._wheels:
            p.resetJointState(self.body_id, j, 0.0, v / pr.wheel_radius_m, physicsClientId=c)
        for j in self._steer:
            p.resetJointState(self.body_id, j, 0.0, 0.0, physicsClientId=c)
        self._v_target = v
        self._delta_target = 0.0
        self._command = Command(v, 0.0)
        self._set_motors(v, 0.0)

    def state(self) -> EgoState:
        """Rear-axle state read from the simulator."""
        c = self.client
        pos, quat = p.getBasePositionAndOrientation(self.body_id, physicsClientId=c)
        lin, ang = p.getBaseVelocity(self.body_id, physicsClientId=c)
        yaw = p.getEulerFromQuaternion(quat)[2]
        v = lin[0] * np.cos(yaw) + lin[1] * np.sin(yaw)
        return EgoState(float(pos[0]), float(pos[1]), float(v), float(yaw), float(ang[2]))

    def steering_rad(self) -> float:
        """The bicycle steering angle currently targeted (after rate limiting)."""
        return self._delta_target
