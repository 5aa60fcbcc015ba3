"""The arena around the robot: floor, boundary wall, the manipulated block and its goal marker.

The floor surface is at ``z = 0``, so PyBullet positions are already the floor-relative positions
CausalWorld observes. The wall approximates the edu platform's ``frame_wall.stl`` (inner radius
0.242 m, height 0.25 m) by a 16-sided polygon of boxes.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

#: Lateral friction of the block. The block/floor friction that PyBullet uses is the *product* of
#: the two bodies' coefficients, so with 1.0 here the floor coefficient is the effective value.
BLOCK_FRICTION: float = 1.0
#: CausalWorld's block spinning friction.
BLOCK_SPINNING_FRICTION: float = 0.001
WALL_RADIUS: float = 0.242
WALL_HEIGHT: float = 0.25
WALL_SEGMENTS: int = 16
WALL_THICKNESS: float = 0.01
#: Where :meth:`Arena.reset` parks the block for one collision pass: far above anything it could touch.
PARKED_POSITION: list[float] = [0.0, 0.0, 10.0]


class Arena:
    """Static floor and wall plus one cuboid block and a visual-only goal cuboid of the same size.

    Built once per env; episodes only move bodies and change dynamics parameters.

    :param client: PyBullet physics client id.
    :param block_size: edge lengths of the block (and goal), metres, ``[3]``.
    :param mass: initial block mass (kg).
    :param friction: initial effective block/floor lateral friction coefficient.
    """

    def __init__(self, client: int, block_size: np.ndarray, mass: float, friction: float):
        self.client = client
        self.block_size = np.asarray(block_size, dtype=np.float64)
        half = (self.block_size / 2).tolist()
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
        plane_visual = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[0.3, 0.3, 0.001], rgbaColor=[0.85, 0.85, 0.8, 1], physicsClientId=client
        )
        self.floor = p.createMultiBody(0, plane, plane_visual, [0, 0, 0], physicsClientId=client)
        self.wall = self._create_wall()
        box = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
        box_visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.9, 0.6, 0.1, 1], physicsClientId=client)
        self.block = p.createMultiBody(mass, box, box_visual, [0, 0, half[2]], physicsClientId=client)
        p.changeDynamics(
            self.block,
            -1,
            lateralFriction=BLOCK_FRICTION,
            spinningFriction=BLOCK_SPINNING_FRICTION,
            restitution=0.0,
            physicsClientId=client,
        )
        goal_visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.95, 0.45, 0.75, 0.5], physicsClientId=client)
        # No collision shape: the goal is a marker only (the software renderer ignores alpha).
        self.goal = p.createMultiBody(0, -1, goal_visual, [0, 0.08, half[2]], physicsClientId=client)
        self.mass = math.nan
        self.friction = math.nan
        self.set_properties(mass, friction)

    def _create_wall(self) -> list[int]:
        """The wall as one static body per segment.

        Separate bodies, not one compound shape: a compound's bounding box spans the whole arena, so
        the broad phase would pair it with every finger link at every step; a segment's box pairs only
        with the links that are near it. The fingers collide with the wall, as in CausalWorld.
        """
        n = WALL_SEGMENTS
        centre_radius = WALL_RADIUS + WALL_THICKNESS / 2
        side = 2 * WALL_RADIUS * math.tan(math.pi / n) + WALL_THICKNESS
        half = [WALL_THICKNESS / 2, side / 2, WALL_HEIGHT / 2]
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.35, 0.35, 0.4, 1], physicsClientId=self.client)
        segments = []
        for k in range(n):
            a = 2 * math.pi * k / n
            position = [centre_radius * math.cos(a), centre_radius * math.sin(a), WALL_HEIGHT / 2]
            orientation = p.getQuaternionFromEuler([0, 0, a])
            segments.append(p.createMultiBody(0, shape, visual, position, orientation, physicsClientId=self.client))
        return segments

    def ignore_wall_contacts(self, body: int, links: list[int]) -> None:
        """Let ``body``'s ``links`` pass through the wall: for links that cannot reach it, a saving in the
        collision broad phase and nothing else."""
        for segment in self.wall:
            for link in links:
                p.setCollisionFilterPair(segment, body, -1, link, 0, physicsClientId=self.client)

    def set_properties(self, mass: float, friction: float) -> None:
        """Set the block mass and the effective block/floor friction (skipped when unchanged).

        The floor's own coefficient is ``friction / BLOCK_FRICTION``, so that PyBullet's product rule
        gives exactly ``friction`` for the block/floor contact; the finger/block contact stays fixed.
        """
        if mass != self.mass:
            p.changeDynamics(self.block, -1, mass=float(mass), physicsClientId=self.client)
            self.mass = mass
        if friction != self.friction:
            p.changeDynamics(self.floor, -1, lateralFriction=float(friction) / BLOCK_FRICTION, physicsClientId=self.client)
            self.friction = friction

    def reset(self, block_position: np.ndarray, goal_position: np.ndarray, goal_orientation: np.ndarray) -> None:
        """Place the block (at rest, unrotated) and the goal marker, with no contact carried over from before.

        Bullet keeps a contact manifold per touching pair, with the impulses of the last step to warm-start the
        next one, and moving a body does not drop it: a block put back where the last episode left it (an episode
        that never moved it, or ended within ~20 steps) would start warm on the floor, settle otherwise than in a
        fresh env, and the episode (its seed, its policy) would depend on the one before. Parked out of reach, one
        collision pass drops every manifold that no longer touches: the block's, and those of the robot, which
        must be at its start pose already. Every episode then starts as in a fresh env, bit for bit.
        """
        p.resetBasePositionAndOrientation(self.block, PARKED_POSITION, [0, 0, 0, 1], physicsClientId=self.client)
        p.performCollisionDetection(physicsClientId=self.client)
        p.resetBasePositionAndOrientation(self.block, list(block_position), [0, 0, 0, 1], physicsClientId=self.client)
        p.resetBaseVelocity(self.block, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        p.resetBasePositionAndOrientation(self.goal, list(goal_position), list(goal_orientation), physicsClientId=self.client)

    def block_state(self) -> tuple[tuple, tuple, tuple, tuple]:
        """Block position, orientation (xyzw), linear and angular velocity (two PyBullet calls)."""
        pos, orn = p.getBasePositionAndOrientation(self.block, physicsClientId=self.client)
        lin, ang = p.getBaseVelocity(self.block, physicsClientId=self.client)
        return pos, orn, lin, ang
