"""A toy construction brick for `pick_lego`: the irregular, non-convex object with a narrow grasp affordance.

`Brick` is a 2 x 4 brick at DUPLO scale (stud pitch 16 mm): a hollow shell, open underneath, of
64 x 32 x 24 mm (x, y, z) with 2.5 mm walls and top, three tubes along its centre line inside, and
eight studs (9.6 mm across, 5 mm tall) on top, all of ABS (1050 kg/m^3, about 29 g). Its collision
geometry is those 14 primitives -- no convex hull -- so a finger that misses the wall can slip into the
open underside or catch on a stud. At the pick family's reset orientation the hand grasps it across its
32 mm width (fingers on the +y wall, thumb on the -y wall): 1.8 cm narrower than the 5 cm cube.

Elements: body `name` (its frame at the shell's centre, x along the long side), free joint
``f"{name}_free"``, geoms ``f"{name}_top"``, ``f"{name}_wall_{py,ny,px,nx}"``, ``f"{name}_tube{k}"``,
``f"{name}_stud{k}"``, site ``f"{name}_site"`` at its centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

from retarget.errors import ConfigError
from teleop.sim.scene import SceneObject

PITCH_M = 0.016  # stud pitch [m] (DUPLO)


@dataclass(frozen=True)
class Brick(SceneObject):
    name: str = "brick"
    studs: tuple[int, int] = (4, 2)  # studs along x, y; the shell is studs * pitch long and wide
    height: float = 0.024  # [m] shell height (without the studs)
    wall: float = 0.0025  # [m] wall and top thickness
    stud_radius: float = 0.0048  # [m]
    stud_height: float = 0.005  # [m]
    tube_radius: float = 0.0065  # [m] the tubes under the top, between the studs
    density: float = 1050.0  # [kg/m^3] ABS
    pos: tuple[float, float, float] = (0.45, 0.05, 0.012)  # [m] shell centre in the base frame
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    friction: float = 0.8  # ABS on the pads (the cube's is 1.0)
    rgba: tuple[float, float, float, float] = (0.95, 0.75, 0.1, 1.0)

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigError("object name must not be empty")
        if min(self.studs) < 1 or max(self.studs) > 8:
            raise ConfigError(f"studs must be 1..8 along each side, got {self.studs}")
        if not 0.01 <= self.height <= 0.1:
            raise ConfigError(f"brick height must be in [0.01, 0.1] m, got {self.height}")
        if not 0.001 <= self.wall <= min(self.size[0], self.size[1]) / 4:
            raise ConfigError(f"wall must be in [1 mm, a quarter of the width], got {self.wall}")
        if not 0.0 < self.stud_radius < PITCH_M / 2 or not 0.0 < self.stud_height <= 0.02:
            raise ConfigError("stud_radius must be in (0, pitch / 2) and stud_height in (0, 0.02] m")
        if not 0.0 < self.tube_radius < PITCH_M / 2:
            raise ConfigError(f"tube_radius must be in (0, {PITCH_M / 2}) m, got {self.tube_radius}")
        if not 100.0 <= self.density <= 5000.0:
            raise ConfigError(f"density must be in [100, 5000] kg/m^3, got {self.density}")
        if not 0.0 < self.friction <= 5.0:
            raise ConfigError(f"friction must be in (0, 5], got {self.friction}")

    @property
    def size(self) -> tuple[float, float, float]:
        """Shell extents (x, y, z) [m] (the studs add `stud_height` on top)."""
        return (self.studs[0] * PITCH_M, self.studs[1] * PITCH_M, self.height)

    @property
    def top_above_centre_m(self) -> float:
        """Height of the stud tops above the body frame [m]."""
        return self.height / 2 + self.stud_height

    def add_to(self, spec: mujoco.MjSpec) -> None:
        L, W, H = self.size
        t = self.wall
        body = spec.worldbody.add_body(name=self.name, pos=list(self.pos), quat=list(self.quat))
        body.add_freejoint(name=f"{self.name}_free")
        common = dict(density=self.density, friction=[self.friction, 0.01, 0.0001], condim=4, rgba=list(self.rgba))
        box = mujoco.mjtGeom.mjGEOM_BOX
        cyl = mujoco.mjtGeom.mjGEOM_CYLINDER
        top = [L / 2, W / 2, t / 2]
        body.add_geom(name=f"{self.name}_top", type=box, size=top, pos=[0, 0, H / 2 - t / 2], **common)
        wall_h = (H - t) / 2  # half height of the walls under the top
        wall_z = -t / 2
        for tag, pos, size in (
            ("py", (0.0, W / 2 - t / 2, wall_z), (L / 2, t / 2, wall_h)),
            ("ny", (0.0, -W / 2 + t / 2, wall_z), (L / 2, t / 2, wall_h)),
            ("px", (L / 2 - t / 2, 0.0, wall_z), (t / 2, W / 2 - t, wall_h)),
            ("nx", (-L / 2 + t / 2, 0.0, wall_z), (t / 2, W / 2 - t, wall_h)),
        ):
            body.add_geom(name=f"{self.name}_wall_{tag}", type=box, size=list(size), pos=list(pos), **common)
        nx, ny = self.studs
        k = 0
        for i in range(nx):
            for j in range(ny):
                x, y = (i - (nx - 1) / 2) * PITCH_M, (j - (ny - 1) / 2) * PITCH_M
                body.add_geom(
                    name=f"{self.name}_stud{k}", type=cyl, size=[self.stud_radius, self.stud_height / 2, 0.0],
                    pos=[x, y, H / 2 + self.stud_height / 2], **common,
                )  # fmt: skip
                k += 1
        # tubes: where four studs meet (one row for a 2-wide brick), hanging from the top to the bottom edge
        for i in range(nx - 1):
            for j in range(max(1, ny - 1)):
                x = (i - (nx - 2) / 2) * PITCH_M
                y = (j - (ny - 2) / 2) * PITCH_M if ny > 1 else 0.0
                body.add_geom(
                    name=f"{self.name}_tube{i * max(1, ny - 1) + j}", type=cyl, size=[self.tube_radius, wall_h, 0.0],
                    pos=[x, y, wall_z], **common,
                )  # fmt: skip
        body.add_site(name=f"{self.name}_site", size=[0.003, 0.0, 0.0], group=4)
