"""The smoke sweep's data for infra/ci/docker.sh, made inside the image: two short episodes of
the package's HalfCheetahVel behavior policies, written where the sweep's dataset lookup looks
first ($AEGIS_DATA_DIR/{Task}.hdf5, here /work/out/data). Wiring only, like the smoke preset."""

from aegis.behavior.build import Recipe, make_dataset
from aegis.behavior.schedules import Constant

TASK = "OfflineHalfCheetahVelocityGymnasium-v1"
SMALL = Recipe(schedules=(Constant(0.7), Constant(1.2)), noise_levels=(0.1,), repeats=1,
               max_steps=200, batch=2)

print(make_dataset(TASK, f"/work/out/data/{TASK}.hdf5", progress=False, recipe=SMALL))
