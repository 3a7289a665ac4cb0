"""Archives relocalized on Ray Data: one engine per actor, frames decoded inside the actors.

    import thermalloc.ray
    ds = thermalloc.ray.relocalize("/data/run42/*.png", "model.safetensors", actors=4, gpus_per_actor=1)
    ds.write_parquet("/data/run42-poses")

Each actor of the pool owns one :class:`thermalloc.Engine` and takes batches of its capacity; a
frame that cannot be read or posed becomes a row with ``error`` set, not a failed job. Ray Data
restarts an actor that dies and retries its batches, so every frame comes out exactly once.
Needs the ``ray`` extra: ``pip install "thermalloc[ray]"``.
"""

import glob
import os
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np

import thermalloc

POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
# Where path inputs keep their order (the order `thermalloc infer` takes them in), for the filter.
_ORDER = "_order"
# A frame's reference (thermalloc.FrameRef as JSON): what an actor loads it from.
_REF = "_ref"
# Adapter types that are GPUs: what Ray's GPU ids count (llvmpipe, a CPU adapter, is not one).
GPU_TYPES = ("DiscreteGpu", "IntegratedGpu")

Inputs = Union[str, "os.PathLike[str]", Sequence[Union[str, "os.PathLike[str]"]], Any]


def adapter_for_gpu(gpu_id: int, adapters: Sequence[Dict[str, Any]]) -> int:
    """The ``adapter_index`` of Ray GPU ``gpu_id``: the ``gpu_id``-th GPU adapter in wgpu's order.

    wgpu ignores ``CUDA_VISIBLE_DEVICES``, so the id Ray assigned is mapped to an adapter here.
    Vulkan lists a machine's GPUs in PCI bus order, as ``nvidia-smi`` and Ray number them."""
    gpus = [a for a in adapters if a["device_type"] in GPU_TYPES]
    if not 0 <= gpu_id < len(gpus):
        names = [f"{a['name']} ({a['device_type']})" for a in adapters]
        raise thermalloc.ThermallocError(
            f"Ray assigned GPU {gpu_id}, but wgpu sees {len(gpus)} GPU adapters: {names}"
        )
    return int(gpus[gpu_id]["index"])


def expand_inputs(
    inputs: Union[str, "os.PathLike[str]", Sequence[Any]], image_topic: Optional[str] = None
) -> list:
    """The frames of a path, a folder, a glob, or a sequence of them, as ``thermalloc.FrameRef``,
    opened as the CLI opens them (folders in name order, FLIR recordings and bags into their
    frames, named ``FILE#i``). Each reference goes to an actor, which reads that frame alone."""
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    named = []
    for item in inputs:
        item = os.fspath(item)
        if glob.has_magic(item):
            matched = sorted(glob.glob(item))
            if not matched:
                raise thermalloc.ThermallocError(f"the glob {item!r} matches no files")
            named.extend(matched)
        else:
            named.append(item)
    if not named:
        raise thermalloc.ThermallocError("no frames given: expected paths, folders or a glob")
    return thermalloc.open(named, image_topic=image_topic)


def _frames_dataset(inputs: Inputs, image_topic: Optional[str] = None):
    """A dataset of frames to pose and whether it carries ``_order``: ``path`` (the frame's
    name), ``ref`` (its reference as JSON) and ``_order`` rows for paths, else the user's
    dataset, which must have a ``bytes`` or ``path`` column and something to name each frame."""
    import ray.data

    if isinstance(inputs, ray.data.Dataset):
        columns = set(inputs.columns() or [])
        if not columns & {"bytes", "path"}:
            raise thermalloc.ThermallocError(
                f"a dataset with columns {sorted(columns)}: expected a `bytes` column (PNG/TIFF "
                "file contents) or a `path` column"
            )
        if "bytes" in columns and not columns & {"frame", "path"}:
            raise thermalloc.ThermallocError(
                "a dataset of `bytes` needs a `frame` or `path` column to name each frame "
                "(ray.data.read_binary_files(..., include_paths=True) gives `path`)"
            )
        return inputs, False
    refs = expand_inputs(inputs, image_topic)
    rows = [{"path": r.name, _REF: r.to_json(), _ORDER: i} for i, r in enumerate(refs)]
    return ray.data.from_items(rows), True


class Relocalizer:
    """The callable class of the actor pool: one engine, a batch of frames in, a table out."""

    def __init__(self, weights, backend, precision, max_batch, gpus_per_actor):
        adapter_index = None
        if gpus_per_actor > 0:
            import ray

            gpu_ids = ray.get_gpu_ids()
            if not gpu_ids:
                raise thermalloc.ThermallocError("the actor asked for a GPU but Ray gave it none")
            adapter_index = adapter_for_gpu(int(gpu_ids[0]), thermalloc.adapters())
        self.engine = thermalloc.Engine(
            weights,
            backend=backend,
            max_batch=max_batch,
            precision=precision,
            adapter_index=adapter_index,
        )

    def _decode(self, batch, i):
        if "bytes" in batch:
            name = batch["path"][i] if "path" in batch else batch["frame"][i]
            return thermalloc.decode(bytes(batch["bytes"][i]), name=str(name))
        if _REF in batch:
            return thermalloc.FrameRef.from_json(str(batch[_REF][i])).load()
        return thermalloc.load(str(batch["path"][i]))

    def _poses(self, frames):
        """Poses of decoded frames: together, or one by one where the batch fails, so that
        one frame's error stays that frame's."""
        try:
            return list(self.engine.infer(frames)), [None] * len(frames)
        except (thermalloc.ThermallocError, ValueError, TypeError):
            poses, errors = [], []
            for frame in frames:
                try:
                    poses.append(self.engine.infer(frame)[0])
                    errors.append(None)
                except (thermalloc.ThermallocError, ValueError, TypeError) as e:
                    poses.append(None)
                    errors.append(str(e))
            return poses, errors

    def __call__(self, batch: Dict[str, np.ndarray]):
        import pyarrow as pa

        n = len(next(iter(batch.values())))
        names = batch["frame"] if "frame" in batch else batch["path"]
        errors: list = [None] * n
        decoded, rows = [], []
        for i in range(n):
            try:
                decoded.append(self._decode(batch, i))
                rows.append(i)
            except (thermalloc.ThermallocError, ValueError, TypeError, OSError) as e:
                errors[i] = str(e)
        poses = np.full((n, 7), np.nan, dtype=np.float32)
        if decoded:
            got, failed = self._poses(decoded)
            for i, pose, error in zip(rows, got, failed, strict=True):
                if error is None:
                    poses[i] = pose
                else:
                    errors[i] = error
        columns = {"frame": pa.array(list(names))}
        for k, name in enumerate(POSE_COLUMNS):
            columns[name] = pa.array(poses[:, k], type=pa.float32())
        columns["error"] = pa.array(errors, type=pa.string())
        if _ORDER in batch:
            columns[_ORDER] = pa.array(batch[_ORDER], type=pa.int64())
        return pa.table(columns)


class Smoother:
    """The causal pose filter over the whole job, in frame order, on one CPU engine."""

    def __init__(self, weights):
        self.engine = thermalloc.Engine(weights, backend="cpu")

    def __call__(self, table):
        import pyarrow as pa

        ok = np.array([e is None for e in table.column("error").to_pylist()], dtype=bool)
        poses = np.stack([table.column(c).to_numpy() for c in POSE_COLUMNS], axis=1)
        poses = poses.astype(np.float32)
        if ok.any():
            frames = np.flatnonzero(ok).astype(np.uint64).tolist()
            poses[ok] = self.engine.filter(np.ascontiguousarray(poses[ok]), frames)
        for k, name in enumerate(POSE_COLUMNS):
            table = table.set_column(
                table.schema.get_field_index(name), name, pa.array(poses[:, k], type=pa.float32())
            )
        return table


def relocalize(
    paths_or_dataset: Inputs,
    weights: Union[str, "os.PathLike[str]"],
    *,
    actors: Optional[int] = None,
    gpus_per_actor: float = 0,
    batch_size: Optional[int] = None,
    precision: str = "f32",
    filter: bool = False,
    cpus_per_actor: float = 1.0,
    backend: str = "gpu",
    image_topic: Optional[str] = None,
):
    """The pose of every frame, as a lazy ``ray.data.Dataset`` with columns ``frame, x, y, z,
    qw, qx, qy, qz, error``.

    ``paths_or_dataset``: a PNG/TIFF path, a folder, a glob, a sequence of them, or a dataset
    with a ``bytes`` or ``path`` column (``frame`` is its ``frame`` column, else its ``path``).
    ``actors`` engines (default: one per ``gpus_per_actor`` of the cluster's GPUs, else one),
    each taking ``batch_size`` frames at a time (default 8) with ``cpus_per_actor`` CPUs.
    ``filter`` smooths the poses in frame order (path order for paths, else sorted by
    ``frame``) with the causal pose filter; without it rows come in no particular order.
    ``image_topic``: a bag's image topic (default: its only one)."""
    import ray
    import ray.data

    weights = os.fspath(weights)
    if not os.path.isfile(weights):
        raise thermalloc.ThermallocError(f"weights file {weights}: no such file")
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"batch_size {batch_size}: expected at least 1")
    if actors is not None and actors < 1:
        raise ValueError(f"actors {actors}: expected at least 1")
    if gpus_per_actor < 0:
        raise ValueError(f"gpus_per_actor {gpus_per_actor}: expected 0 or more")
    if actors is None:
        gpus = ray.cluster_resources().get("GPU", 0) if gpus_per_actor > 0 else 0
        actors = max(1, int(gpus // gpus_per_actor)) if gpus_per_actor > 0 else 1
    batch = batch_size or 8
    frames, ordered = _frames_dataset(paths_or_dataset, image_topic)
    ds = frames.map_batches(
        Relocalizer,
        fn_constructor_kwargs={
            "weights": weights,
            "backend": backend,
            "precision": precision,
            "max_batch": batch,
            "gpus_per_actor": gpus_per_actor,
        },
        compute=ray.data.ActorPoolStrategy(size=actors),
        batch_size=batch,
        batch_format="numpy",
        num_cpus=cpus_per_actor,
        num_gpus=gpus_per_actor,
    )
    if filter:
        ds = ds.sort(_ORDER if ordered else "frame").repartition(1).map_batches(
            Smoother,
            fn_constructor_kwargs={"weights": weights},
            compute=ray.data.ActorPoolStrategy(size=1),
            batch_size=None,
            batch_format="pyarrow",
            num_cpus=min(cpus_per_actor, 1.0),
        )
    if ordered:
        ds = ds.drop_columns([_ORDER])
    return ds


__all__ = ["relocalize", "adapter_for_gpu", "expand_inputs", "Relocalizer", "Smoother"]
