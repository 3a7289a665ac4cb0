"""A weights file as an ONNX model, for ONNX Runtime (the peer the engine is measured against):
the network from its preprocessed input [B, 3, H, W] to the poses [B, 7] (x, y, z, qw, qx,
qy, qz: metric positions and unit quaternions, w >= 0, as `thermalloc infer` prints them).
§4's preprocessing stays outside, as ORT users run it.

    python -m thermalloc_train.export_onnx --weights model.safetensors --out model.onnx --batch 8
"""

import argparse
import warnings

import torch
from torch import nn

from .model import PoseModel, load


class Poses(nn.Module):
    """`model.poses` as one output tensor."""

    def __init__(self, model: PoseModel):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        position, rotation = self.model.poses(x)
        return torch.cat([position, rotation], dim=-1)


def export(weights: str, out: str, batch: int) -> None:
    """The weights file's network at a fixed batch (ORT's WebGPU EP plans for fixed shapes)."""
    if batch < 1:
        raise ValueError(f"batch {batch}: expected at least 1")
    model = load(weights, dropout=0.0).eval()
    cfg = model.cfg
    example = torch.zeros(batch, 3, cfg.input_height, cfg.input_width)
    # The TorchScript exporter: the torch.export one wants onnxscript, and gives the same graph.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(Poses(model), (example,), out, input_names=["input"], output_names=["poses"],
                          opset_version=17, dynamo=False)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m thermalloc_train.export_onnx", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True, help="a safetensors file the engine reads")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--batch", type=int, default=1, help="frames per run (fixed in the graph)")
    a = p.parse_args(argv)
    export(a.weights, a.out, a.batch)


if __name__ == "__main__":
    main()
