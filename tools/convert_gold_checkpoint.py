#!/usr/bin/env python3
"""Convert an official GOLD stage-1 checkpoint (PyTorch .pt) to safetensors for sago.

    python tools/convert_gold_checkpoint.py best_model.pt gold.safetensors
    sago-gold import --checkpoint gold.safetensors --out model.safetensors

The state_dict names are kept as they are (ocl_encoder.*, ocl_decoder.*, dino_encoder.*);
a DistributedDataParallel `module.` prefix is removed. A checkpoint that is a dict holding
the state dict under `model`, `state_dict` or `model_state_dict` is unwrapped. Every tensor
is written as float32. Needs PyTorch and NumPy (no other package): the safetensors file is
written directly (8-byte little-endian header length, JSON header, raw data).
"""

import argparse
import json
import struct
import sys


def load_state_dict(path):
    import torch

    obj = torch.load(path, map_location="cpu", weights_only=False)
    for key in ("model", "state_dict", "model_state_dict"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
            break
    if hasattr(obj, "state_dict"):
        obj = obj.state_dict()
    if not isinstance(obj, dict):
        raise SystemExit(f"{path}: no state dict found (got {type(obj).__name__})")
    out = {}
    for name, t in obj.items():
        if not hasattr(t, "detach"):
            continue
        if name.startswith("module."):
            name = name[len("module."):]
        out[name] = t.detach().to("cpu").float().contiguous().numpy()
    return out


def write_safetensors(path, tensors, metadata):
    header = {"__metadata__": metadata} if metadata else {}
    offset = 0
    names = sorted(tensors)
    for name in names:
        n = tensors[name].nbytes
        header[name] = {"dtype": "F32", "shape": list(tensors[name].shape), "data_offsets": [offset, offset + n]}
        offset += n
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        for name in names:
            f.write(tensors[name].astype("<f4").tobytes())
    import os

    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", help="official GOLD .pt checkpoint")
    ap.add_argument("out", help="output .safetensors")
    ap.add_argument("--drop-dino", action="store_true", help="leave out the frozen DINO weights (dino_encoder.*)")
    args = ap.parse_args()
    tensors = load_state_dict(args.checkpoint)
    if args.drop_dino:
        tensors = {k: v for k, v in tensors.items() if not k.startswith("dino_encoder.")}
    protos = tensors.get("ocl_encoder.protos")
    write_safetensors(args.out, tensors, {"source": args.checkpoint.split("/")[-1]})
    c = f", C = {protos.shape[0]}" if protos is not None else ""
    print(f"{len(tensors)} tensors{c} -> {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
