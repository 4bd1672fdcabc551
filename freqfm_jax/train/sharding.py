"""Data-parallel (+ optional fsdp) sharding over the local devices (train.devices: all, or the
first n) with jax.sharding.

The mesh has axes ("data", "fsdp"). The batch is split over both axes; parameters are replicated
over "data" and, when mesh_fsdp > 1, their largest divisible dimension is split over "fsdp".
The same code runs on one CPU (a 1x1 mesh).
"""
import numpy as np
import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

BATCH_AXES = ("data", "fsdp")


def make_mesh(train_cfg) -> Mesh:
    devices, n = jax.devices(), int(train_cfg.devices)
    if not 0 <= n <= len(devices):
        raise ValueError(f"config field 'train.devices': {n} devices asked for, "
                         f"{len(devices)} present ({devices[0].platform}; 0: all)")
    devices = np.asarray(devices[:n] if n else devices)
    fsdp = int(train_cfg.mesh_fsdp)
    data = int(train_cfg.mesh_data)
    if data == -1:
        if len(devices) % fsdp:
            raise ValueError(
                f"config field 'train.mesh_fsdp': {fsdp} does not divide {len(devices)} devices")
        data = len(devices) // fsdp
    if data * fsdp != len(devices):
        raise ValueError(
            f"config fields 'train.mesh_data' x 'train.mesh_fsdp' = {data} x {fsdp} must equal "
            f"the {len(devices)} devices")
    return Mesh(devices.reshape(data, fsdp), BATCH_AXES)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Batches of k updates, [k, B, ...] (train/step.py): B split over the mesh."""
    return NamedSharding(mesh, P(None, BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def _param_spec(shape, fsdp: int) -> P:
    if fsdp == 1 or not shape:
        return P()
    # Shard the largest dimension that the fsdp axis divides; tiny or indivisible leaves replicate.
    order = sorted(range(len(shape)), key=lambda i: -shape[i])
    for i in order:
        if shape[i] % fsdp == 0 and shape[i] >= fsdp * 8:
            spec = [None] * len(shape)
            spec[i] = "fsdp"
            return P(*spec)
    return P()


def param_shardings(mesh: Mesh, params):
    fsdp = mesh.shape["fsdp"]
    return jax.tree.map(lambda x: NamedSharding(mesh, _param_spec(np.shape(x), fsdp)), params)


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
    if batch_size % mesh.size:
        raise ValueError(
            f"config field 'data.batch_size': {batch_size} is not divisible by the {mesh.size} "
            "devices of the mesh")
