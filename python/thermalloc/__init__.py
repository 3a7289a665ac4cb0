"""thermalloc: ThermalLoc thermal-camera relocalization on any GPU.

    import thermalloc
    engine = thermalloc.Engine("model.safetensors", backend="gpu", adapter=None, max_batch=8)
    poses = engine.infer(frames)   # numpy (N, 7) float32: x, y, z, qw, qx, qy, qz
    for index, pose in engine.stream(camera_frames(), filter=True):  # live, in order
        ...

``frames``: a numpy array (H, W) or (N, H, W) of uint8 or uint16, a list of such arrays, or a
list of PNG/TIFF paths. 8-bit values are on the 8-bit scale as they are; 16-bit values (raw
counts) go through the weights file's ``raw_range`` (§4 of the model contract). The GIL is
released while the engine works; one engine shared by threads runs their calls one at a time.
"""

from ._native import Engine, PoseStream, ThermallocError, __version__

__all__ = ["Engine", "PoseStream", "ThermallocError", "__version__"]
