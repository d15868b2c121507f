"""A simulated plant behind the embedded loop's hardware-adapter interface.

:class:`SimulatedHardware` is the plant of :mod:`sims._plant` for ``n`` actuators, in its
NumPy twin (:class:`sims.internal.numpy_baseline.NumpyPlant`), stepped once per
``write_duty``. The segment node runs against it by default. It uses the same equations
and the same sensor-noise words as :func:`sims.rollout`, so a node's loop reproduces a
rollout on the same plant and setpoints to float32 tolerance (``tests/test_node.py``).
"""

from __future__ import annotations

import numpy as np

from ._numpy_baseline import NumpyPlant, sensor_noise
from ._plant import PlantParams
from ._rollout import noise_seeds


class SimulatedHardware:
    """``n`` simulated actuators (``plant_params`` with leading axis ``(n,)``) at tick ``dt`` [s].

    ``seed`` draws the sensor-noise seeds as :func:`sims.rollout` does. ``safe_state`` holds
    the valves at 50 % until the next ``write_duty``; the plant keeps running on ticks the
    loop does not write (a real actuator does not stop either).
    """

    #: Sensor noise is drawn for this many ticks at once: the same words as one tick at a time
    #: (elementwise, bit for bit), for a fraction of the per-tick cost of the hash in NumPy.
    noise_block_ticks = 1024

    def __init__(self, plant_params: PlantParams, dt: float, seed: int = 0):
        n = int(np.size(plant_params.a1))
        self.n_segments = n
        self.plant = NumpyPlant(plant_params, dt, np.asarray(noise_seeds(seed, n)), np.float32)
        self._tick = 0
        self._duty = np.full(n, 50.0, np.float32)
        self._noise_start = -1
        self._noise_rows = np.zeros((0, n), np.float32)

    def read_sensor(self, tick: int) -> np.ndarray:
        self._catch_up(tick)
        return self.plant.measure(tick, self._noise(tick))

    def _noise(self, tick: int) -> np.ndarray:
        """The noise of ``tick`` ``(n,)``, from the block of ``noise_block_ticks`` holding it."""
        start = tick - tick % self.noise_block_ticks
        if start != self._noise_start:
            ticks = np.arange(start, start + self.noise_block_ticks, dtype=np.int64)
            self._noise_rows = sensor_noise(self.plant.seeds[None, :], ticks[:, None])
            self._noise_start = start
        return self._noise_rows[tick - start]

    def write_duty(self, tick: int, duty) -> None:
        self._catch_up(tick)
        self._duty = np.asarray(duty, np.float32).reshape(self.n_segments)
        self.plant.step(self._duty, self._tick)
        self._tick += 1

    def _catch_up(self, tick: int) -> None:
        while self._tick < tick:
            self.plant.step(self._duty, self._tick)
            self._tick += 1

    def safe_state(self) -> None:
        self._duty = np.full(self.n_segments, 50.0, np.float32)

    def close(self) -> None:
        self.safe_state()

    @property
    def x(self) -> np.ndarray:
        """The true angles [rad] (without sensor noise)."""
        return self.plant.x.copy()
