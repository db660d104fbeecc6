"""Everything that exists in a generated sequence, independent of the cameras: track, scenery,
cars and their animation, illumination. Picklable (no Embree objects), so worker processes can
receive it and build their own ray-tracing scenes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from monaco4d.synth.car import Animator, CarMesh, CarSpec, build_car_mesh, make_cars
from monaco4d.synth.lighting import ILLUMINATIONS, Illumination
from monaco4d.synth.scenery import StaticScene, build_scenery
from monaco4d.synth.track import Track, build_track


@dataclass
class World:
    track: Track
    scenery: StaticScene
    car_mesh: CarMesh
    cars: list[CarSpec]
    animator: Animator
    illumination: Illumination
    seed: int

    @property
    def faces_per_car(self) -> int:
        return len(self.car_mesh.faces)

    def dynamic_faces(self) -> np.ndarray:
        """Faces ``[C * F, 3]`` indexing :meth:`Animator.world_vertices` (car-major)."""
        nv = len(self.car_mesh.verts)
        return np.concatenate([self.car_mesh.faces + i * nv for i in range(len(self.cars))]) if self.cars else \
            np.zeros((0, 3), dtype=np.int64)


def build_world(section: str, n_cars: int, illumination: str, seed: int, duration: float) -> World:
    """duration: clip length in seconds (the leader passes the section's focus at mid-clip)."""
    rng = np.random.default_rng([seed, 4242])
    track = build_track(section)
    scenery = build_scenery(track, seed)
    mesh = build_car_mesh()
    cars = make_cars(n_cars, rng)
    return World(track, scenery, mesh, cars, Animator(track, cars, mesh, duration), ILLUMINATIONS[illumination], seed)
