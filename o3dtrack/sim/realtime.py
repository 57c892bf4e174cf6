"""A simulated camera drawing the virtual arm in real time, for the live virtual rig."""

from __future__ import annotations

import numpy as np

from o3dtrack.sim.camera import NoiseModel


class SimCamera:
    """A simulated D435 drawing the virtual arm as it really is (``VirtualArm.true_deg``), in
    real time at ``fps``; a frame whose time has passed before the last was drawn is dropped.

    Parameters
    ----------
    camera : o3dtrack.sim.camera.DepthCamera
    virtual : o3dtrack.sim.virtual_arm.VirtualArm
    renderer : o3dtrack.sim.render.Renderer
    fps : float
    seed : int
    """

    depth_scale = 1000.0

    def __init__(self, camera, virtual, renderer, *, fps=6.0, seed=0):

        self.camera, self.virtual, self.renderer = camera, virtual, renderer
        self.name, self.fps = camera.name, float(fps)
        self.K, self.width, self.height = camera.K, camera.width, camera.height
        self.cam2robot = camera.cam2robot
        self.device_name, self.serial_number = ("Intel RealSense D435 (o3dtrack simulator)",
                                                f"sim-{camera.name}")
        self._noise, self._rng = NoiseModel(), np.random.default_rng(seed)
        self.truth = []  # (time from t0, true angles in degrees) of every frame drawn

    def frames(self, stop, clock, t0, stats):
        """Yield (time from t0, colour, depth, mask) until ``stop`` is set."""
        period, tick = 1.0 / self.fps, 0
        while not stop.is_set():
            due = t0 + tick * period
            wait = due - clock()
            if wait > 0:
                stop.wait(wait)
                continue
            behind = int((clock() - due) / period)
            if behind:  # the frames due meanwhile were never taken
                stats.dropped += behind
                tick += behind
                due = t0 + tick * period
            true = self.virtual.true_deg(due)
            self.truth.append((due - t0, *true))
            angles = np.radians(true)
            color, depth, mask = self.renderer.render(self.camera, angles, noise=self._noise,
                                                      rng=self._rng, timestamp=due - t0)
            yield due - t0, color, depth, mask
            tick += 1
