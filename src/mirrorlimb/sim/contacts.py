"""Which hands touch a scene object, read from MuJoCo's active contacts without allocating
per call beyond a few small views (the control thread runs it every few ticks)."""

from __future__ import annotations

import mujoco
import numpy as np

from mirrorlimb.robots import Robot


class HandContacts:
    """Per hand of ``robot`` (in ``sides`` order), whether any geom of the hand (its wrist
    link and the links below) is in contact with any geom of a free body (a scene object)."""

    def __init__(self, robot: Robot, model: mujoco.MjModel) -> None:
        frames = {f.name: f.parent for f in robot.definition.frames}
        self.sides: tuple[str, ...] = tuple(h.name for h in robot.hands)
        # geom -> hand index (-1: none), geom -> is on a scene object
        self._geom_hand = np.full(model.ngeom, -1, dtype=np.intp)
        self._geom_object = np.zeros(model.ngeom, dtype=bool)
        body_names = [
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(model.nbody)
        ]
        for k, hand in enumerate(robot.hands):
            links = robot._links_below({frames.get(hand.wrist_frame, hand.wrist_frame)})
            for g in range(model.ngeom):
                if body_names[int(model.geom_bodyid[g])] in links:
                    self._geom_hand[g] = k
        free_bodies = {
            int(model.jnt_bodyid[j])
            for j in range(model.njnt)
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
        }
        for g in range(model.ngeom):
            self._geom_object[g] = int(model.geom_bodyid[g]) in free_bodies
        self._n = len(self.sides)

    def touching(self, data: mujoco.MjData, out: np.ndarray) -> np.ndarray:
        """Fill ``out`` (n_hands,) bool: hand k touches an object; returns ``out``."""
        out[:] = False
        ncon = int(data.ncon)
        if ncon == 0 or self._n == 0:
            return out
        geom = data.contact.geom
        for i in range(ncon):
            g1 = int(geom[i, 0])
            g2 = int(geom[i, 1])
            h1 = self._geom_hand[g1]
            h2 = self._geom_hand[g2]
            if h1 >= 0 and self._geom_object[g2]:
                out[h1] = True
            elif h2 >= 0 and self._geom_object[g1]:
                out[h2] = True
        return out
