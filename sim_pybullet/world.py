"""The PyBullet world: one DIRECT client per World, fixed 240 Hz physics under a 10 Hz tick."""

from __future__ import annotations

import pybullet as p

from .layout import Layout
from .state import EgoState
from .vehicle import Vehicle, VehicleParams

GROUND_FRICTION = 1.0
MERGED_BOXES = 100  # boxes per compound body with merge_static


class World:
    """A physics client holding the ground, the static scenery of a ``Layout`` and vehicles.

    Several worlds can live in one process: every PyBullet call names this world's client.
    Use it as a context manager (or call ``close``) so the client is released.
    """

    client: int = -1  # class default, so that close() works on a half-built World

    def __init__(self, layout: Layout, *, physics_dt_s: float = 1.0 / 240.0,
                 control_dt_s: float = 0.1, merge_static: bool = False):
        """merge_static: build the layout's boxes as compound bodies, one per kind and
        ``MERGED_BOXES`` boxes, instead of one body per box. Bullet steps every body, static
        ones too: the town's ~900 boxes cost ~8 ms per tick as bodies, 0.1 ms as compounds.
        Contacts and lidar hits then name the compound (its kind in ``static_kinds``)."""
        if not (physics_dt_s > 0 and control_dt_s > 0):
            raise ValueError(f"control_dt_s={control_dt_s} and physics_dt_s={physics_dt_s} must be > 0")
        substeps = control_dt_s / physics_dt_s
        if round(substeps) < 1 or abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(f"control_dt_s={control_dt_s} must be a positive multiple of "
                             f"physics_dt_s={physics_dt_s}")
        self.layout = layout
        self.physics_dt_s = physics_dt_s
        self.control_dt_s = control_dt_s
        self.substeps = int(round(substeps))
        self.tick = 0  # control ticks done; time is derived so it does not drift (10 x 0.1 != 1.0)
        self.client = p.connect(p.DIRECT)
        c = self.client
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(physics_dt_s, physicsClientId=c)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self.ground_id = p.createMultiBody(0, plane, physicsClientId=c)
        p.changeDynamics(self.ground_id, -1, lateralFriction=GROUND_FRICTION, physicsClientId=c)
        self.static_ids: list[int] = []
        self.static_kinds: dict[int, str] = {}  # static body id -> its boxes' kind
        if merge_static:
            for kind in dict.fromkeys(b.kind for b in layout.boxes):
                boxes = [b for b in layout.boxes if b.kind == kind]
                for k in range(0, len(boxes), MERGED_BOXES):
                    part = boxes[k:k + MERGED_BOXES]
                    shape = p.createCollisionShapeArray(
                        [p.GEOM_BOX] * len(part),
                        halfExtents=[[b.length_m / 2, b.width_m / 2, b.height_m / 2] for b in part],
                        collisionFramePositions=[[b.x_m, b.y_m, b.height_m / 2] for b in part],
                        collisionFrameOrientations=[p.getQuaternionFromEuler([0, 0, b.yaw_rad]) for b in part],
                        physicsClientId=c)
                    body = p.createMultiBody(0, shape, physicsClientId=c)
                    self.static_ids.append(body)
                    self.static_kinds[body] = kind
        else:
            for box in layout.boxes:
                shape = p.createCollisionShape(
                    p.GEOM_BOX, halfExtents=[box.length_m / 2, box.width_m / 2, box.height_m / 2],
                    physicsClientId=c)
                body = p.createMultiBody(
                    0, shape, basePosition=[box.x_m, box.y_m, box.height_m / 2],
                    baseOrientation=p.getQuaternionFromEuler([0, 0, box.yaw_rad]), physicsClientId=c)
                self.static_ids.append(body)
                self.static_kinds[body] = box.kind
        self.vehicles: list[Vehicle] = []

    def add_vehicle(self, state: EgoState, params: VehicleParams | None = None,
                    name: str = "car") -> Vehicle:
        vehicle = Vehicle(self.client, params or VehicleParams(), state, name=name)
        self.vehicles.append(vehicle)
        return vehicle

    def step(self) -> None:
        """Advance one control tick: every vehicle's motors follow its command, substep by
        substep, under the acceleration and steering-rate limits."""
        c = self.client
        for _ in range(self.substeps):
            for v in self.vehicles:
                v.apply(self.physics_dt_s)
            p.stepSimulation(physicsClientId=c)
        self.tick += 1

    @property
    def time_s(self) -> float:
        return self.tick * self.control_dt_s

    def contacts(self, body_id: int) -> dict[int, tuple[float, float]]:
        """Bodies other than the ground touching ``body_id`` now, each with one contact
        point's world xy (on ``body_id``)."""
        pts = p.getContactPoints(bodyA=body_id, physicsClientId=self.client)
        return {cp[2]: (cp[5][0], cp[5][1]) for cp in pts if cp[2] != self.ground_id}

    def gap_m(self, body_a: int, body_b: int, max_m: float = 30.0) -> float:
        """Closest distance between two bodies' collision shapes, ``inf`` beyond ``max_m``;
        0 when they touch or overlap."""
        pts = p.getClosestPoints(body_a, body_b, max_m, physicsClientId=self.client)
        if not pts:
            return float("inf")
        return max(0.0, min(cp[8] for cp in pts))

    def close(self) -> None:
        if self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass
            self.client = -1

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()
