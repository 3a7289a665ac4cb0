"""thermalloc: ThermalLoc thermal-camera relocalization on any GPU.

    import thermalloc
    engine = thermalloc.Engine("model.safetensors", backend="gpu", adapter=None, max_batch=8)
    poses = engine.infer(frames)   # numpy (N, 7) float32: x, y, z, qw, qx, qy, qz
    for index, pose in engine.stream(camera_frames(), filter=True):  # live, in order
        ...

``frames``: a numpy array (H, W) or (N, H, W) of uint8 or uint16, a list of such arrays, or a
list of PNG/TIFF paths, or a list of ``thermalloc.FrameRef`` (``thermalloc.open(inputs,
image_topic=None)`` finds them in files, folders, FLIR recordings and bags; each pickles to
another process and loads only its own frame there). 8-bit values are on the 8-bit scale as they are; 16-bit values (raw
counts) go through the weights file's ``raw_range`` (§4 of the model contract). The GIL is
released while the engine works; one engine shared by threads runs their calls one at a time.

Beyond one machine (the ``ray`` extra): ``thermalloc.ray.relocalize`` poses an archive on Ray
Data, ``thermalloc.serve.app`` serves many cameras on Ray Serve with dynamic batching.
"""

from ._native import (
    DEFAULT_MAX_PIXELS,
    Engine,
    FrameTooLargeError,
    FrameRef,
    PoseStream,
    ThermallocError,
    __version__,
    adapters,
    decode,
    frame_paths,
    load,
    open,
)

__all__ = [
    "DEFAULT_MAX_PIXELS",
    "Engine",
    "FrameTooLargeError",
    "FrameRef",
    "PoseStream",
    "ThermallocError",
    "__version__",
    "adapters",
    "decode",
    "frame_paths",
    "load",
    "open",
]
