#!/usr/bin/env python3
"""Convert a detectron2 checkpoint to safetensors for `d3g-rcnn` (numpy and the standard library only).

Our R-CNN's parameter names are detectron2's state-dict keys (`backbone.bottom_up.stem.conv1.weight`,
`backbone.fpn_lateral2.bias`, `roi_heads.box_predictor.cls_score.weight`, ...), so nothing is renamed:
the script unwraps the checkpoint, drops what is not a parameter, casts every parameter to float32 and
writes the tensors under their names. In Rust:

    d3g_rcnn::weights::load_detectron2(&varmap, path, &Detectron2LoadOptions::detector(&D3G_RELATION_HEAD_PREFIXES))

Inputs:
- a model-zoo `.pkl` (e.g. `mask_rcnn_R_50_FPN_1x/137260431/model_final_a54504.pkl`): a pickle of
  `{"model": {name: numpy array}, "__author__": ..., "matching_heuristics": ...}`;
- a `.pth` written by `torch.save` (zip format, torch >= 1.6) holding `{"model": state_dict, ...}`
  (detectron2's training checkpoints, with "optimizer", "scheduler", "iteration" beside it) or a bare
  state dict. Torch is not needed: the archive is read with a restricted unpickler;
- a plain pickle of a bare `{name: numpy array}` state dict.

Unpickling is restricted to numpy arrays, torch tensors and plain containers: any other class the file
names is replaced by an inert placeholder (an optimizer's or scheduler's state, never needed here) and
is never imported or called, so a checkpoint cannot run code. A placeholder inside the state dict is
an error naming the key.

Dropped and reported: `pixel_mean`, `pixel_std` (detectron2's input normalisation buffers: d3g-rcnn
applies them itself, `detectron2_pixels`) and every `num_batches_tracked` counter. Errors (exit status
1, message naming the file and the key): a file that is no pickle or torch archive, a Caffe2 `blobs`
pickle (C2 names, which need detectron2's name-matching heuristics), a legacy (pre-1.6) torch file, a
checkpoint without a state dict, a non-numeric or non-float entry.

Usage:
    python scripts/convert_detectron2_to_safetensors.py model_final_a54504.pkl r50-fpn.safetensors
    python scripts/convert_detectron2_to_safetensors.py --strip module. model_0059999.pth out.safetensors
"""

import argparse
import collections
import io
import json
import os
import pickle
import struct
import sys
import tempfile
import zipfile

import numpy as np

# Non-parameter entries of a detectron2 state dict, dropped (and reported).
SKIPPED_NAMES = ("pixel_mean", "pixel_std")
SKIPPED_SUFFIX = "num_batches_tracked"

# torch's storage classes (as pickled by torch.save) and their element types.
TORCH_STORAGES = {
    "DoubleStorage": np.float64,
    "FloatStorage": np.float32,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}
# The magic number that starts a legacy (non-zip) torch.save file.
LEGACY_TORCH_MAGIC = 0x1950A86A20F9469CFC6C

SAFETENSORS_DTYPES = {
    np.dtype(np.float64): "F64",
    np.dtype(np.float32): "F32",
    np.dtype(np.float16): "F16",
    np.dtype(np.int64): "I64",
    np.dtype(np.int32): "I32",
    np.dtype(np.uint8): "U8",
}


class ConversionError(ValueError):
    """A file that is not a convertible detectron2 checkpoint (the message says why, naming the key)."""


class Opaque:
    """Stands for an object of a class the restricted unpickler does not build (never a tensor);
    each such class gets a subclass whose `qualname` names it."""

    qualname = "?"

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        pass

    def __setitem__(self, key, value):
        pass

    def append(self, value):
        pass

    def extend(self, values):
        pass

    def __repr__(self):
        return f"<{self.qualname}>"


class StorageType:
    """A torch storage class, by its element type."""

    def __init__(self, name):
        self.name = name
        self.dtype = np.dtype(TORCH_STORAGES[name])


class TorchStorage:
    """The flat contents of one storage of a torch archive."""

    def __init__(self, array):
        self.array = array


def rebuild_tensor(storage, offset, size, stride, *_rest):
    """`torch._utils._rebuild_tensor_v2` as a numpy array (a copy of the strided view)."""
    if not isinstance(storage, TorchStorage):
        raise ConversionError(f"a tensor whose storage is {storage!r}, not a torch storage")
    flat = storage.array
    item = flat.dtype.itemsize
    size, stride = tuple(size), tuple(stride)
    if len(size) == 0:
        return flat[offset:offset + 1].reshape(()).copy()
    extent = offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1 if all(size) else offset
    if any(s < 0 for s in stride) or extent > flat.size:
        raise ConversionError(f"a tensor of size {size} and stride {stride} reaches past its storage")
    view = np.lib.stride_tricks.as_strided(
        flat[offset:], shape=size, strides=tuple(s * item for s in stride), writeable=False
    )
    return np.array(view, copy=True)


def rebuild_parameter(data, *_rest):
    """`torch._utils._rebuild_parameter`: a parameter is its data."""
    return data


def numpy_reconstruct():
    try:
        from numpy._core.multiarray import _reconstruct, scalar  # numpy >= 2
    except ImportError:  # pragma: no cover (numpy 1.x)
        from numpy.core.multiarray import _reconstruct, scalar
    return _reconstruct, scalar


class RestrictedUnpickler(pickle.Unpickler):
    """Builds numpy arrays, torch tensors (as numpy arrays) and containers; nothing else."""

    def __init__(self, file, storages=None):
        super().__init__(file, encoding="latin1")
        self.storages = storages
        self.reconstruct, self.scalar = numpy_reconstruct()

    def find_class(self, module, name):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if module in ("numpy.core.multiarray", "numpy._core.multiarray"):
            if name == "_reconstruct":
                return self.reconstruct
            if name == "scalar":
                return self.scalar
        if (module, name) == ("numpy", "ndarray"):
            return np.ndarray
        if (module, name) == ("numpy", "dtype"):
            return np.dtype
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return rebuild_tensor
        if module == "torch._utils" and name == "_rebuild_parameter":
            return rebuild_parameter
        if module == "torch" and name in TORCH_STORAGES:
            return StorageType(name)
        return type(name, (Opaque,), {"qualname": f"{module}.{name}"})

    def persistent_load(self, pid):
        if self.storages is None:
            raise pickle.UnpicklingError("a persistent id outside a torch archive")
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")
        kind, key = pid[1], str(pid[2])
        if not isinstance(kind, StorageType):
            raise ConversionError(f"storage {key} has an unsupported type {kind!r}")
        return TorchStorage(self.storages(key, kind.dtype))


def read_torch_zip(path):
    """The object of a zip-format `torch.save` file."""
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkl) != 1:
            raise ConversionError("a zip archive without exactly one data.pkl: not a torch.save file")
        root = pkl[0][: -len("data.pkl")]
        cache = {}

        def storage(key, dtype):
            if key not in cache:
                member = f"{root}data/{key}"
                if member not in names:
                    raise ConversionError(f"the archive lacks the storage {member}")
                raw = z.read(member)
                if len(raw) % dtype.itemsize:
                    raise ConversionError(f"storage {member} is not a whole number of {dtype} values")
                cache[key] = np.frombuffer(raw, dtype=dtype.newbyteorder("<"))
            return cache[key]

        try:
            return RestrictedUnpickler(io.BytesIO(z.read(pkl[0])), storages=storage).load()
        except ConversionError:
            raise
        except Exception as e:
            raise ConversionError(f"{pkl[0]} of the torch archive does not unpickle ({e})") from None


def read_checkpoint(path):
    """The object stored in `path` (a torch zip archive or a pickle)."""
    if zipfile.is_zipfile(path):
        return read_torch_zip(path)
    with open(path, "rb") as f:
        try:
            obj = RestrictedUnpickler(f).load()
        except ConversionError:
            raise
        except Exception as e:  # garbage bytes raise any of a dozen exception types
            raise ConversionError(f"neither a pickle nor a torch.save archive ({e})") from None
    if isinstance(obj, int) and obj == LEGACY_TORCH_MAGIC:
        raise ConversionError(
            "a legacy (torch < 1.6) torch.save file: re-save it with torch.save(..., "
            "_use_new_zipfile_serialization=True) first"
        )
    return obj


def state_dict_of(obj):
    """The `{name: array}` state dict inside a detectron2 checkpoint object."""
    if not isinstance(obj, dict):
        raise ConversionError(f"the file holds a {type(obj).__name__}, not a checkpoint dict")
    if "model" in obj:
        state = obj["model"]
        if not isinstance(state, dict):
            raise ConversionError(f"entry 'model' is a {type(state).__name__}, not a state dict")
        return state
    if "blobs" in obj:
        raise ConversionError(
            "a Caffe2 'blobs' pickle: its names are Caffe2's (res2_0_branch2a_w, ...) and need "
            "detectron2's name matching; load it into detectron2 and save the state dict instead"
        )
    if obj and all(isinstance(k, str) for k in obj) and any(isinstance(v, np.ndarray) for v in obj.values()):
        return obj
    keys = ", ".join(sorted(map(str, obj))[:8])
    raise ConversionError(f"no 'model' entry and not a state dict (top-level keys: {keys})")


def convert_state_dict(state, strip=""):
    """`(tensors, skipped)`: the float32 parameters by name, and the names dropped as non-parameters."""
    out, skipped = {}, []
    for name, value in state.items():
        if not isinstance(name, str):
            raise ConversionError(f"state-dict key {name!r} is not a string")
        if strip and name.startswith(strip):
            name = name[len(strip):]
        if name in SKIPPED_NAMES or name.split(".")[-1] == SKIPPED_SUFFIX:
            skipped.append(name)
            continue
        if name in out:
            raise ConversionError(f"{name}: two entries map to this key after stripping {strip!r}")
        if isinstance(value, Opaque):
            raise ConversionError(f"{name}: an object of class {value.qualname}, not an array")
        if not isinstance(value, np.ndarray):
            raise ConversionError(f"{name}: a {type(value).__name__}, not an array")
        if not np.issubdtype(value.dtype, np.floating):
            raise ConversionError(f"{name}: dtype {value.dtype}, not a float parameter")
        out[name] = np.ascontiguousarray(value, dtype=np.float32)
    return out, sorted(skipped)


def safetensors_bytes(tensors):
    """The safetensors encoding of `{name: numpy array}`: header length, JSON header, data."""
    header, blobs, at = {}, [], 0
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        if a.dtype not in SAFETENSORS_DTYPES:
            raise ConversionError(f"{name}: dtype {a.dtype} has no safetensors code here")
        raw = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {
            "dtype": SAFETENSORS_DTYPES[a.dtype],
            "shape": list(a.shape),
            "data_offsets": [at, at + len(raw)],
        }
        blobs.append(raw)
        at += len(raw)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + b"".join(blobs)


def write_safetensors(path, tensors):
    """Writes `{name: numpy array}` to `path` atomically (a temporary file renamed into place)."""
    data = safetensors_bytes(tensors)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".safetensors")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 otherwise
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def convert(input_path, output_path, strip=""):
    """Converts one checkpoint; returns `(tensors written, names skipped)`."""
    if os.path.exists(output_path) and os.path.samefile(input_path, output_path):
        raise ConversionError("the output would replace the input")
    state = state_dict_of(read_checkpoint(input_path))
    tensors, skipped = convert_state_dict(state, strip=strip)
    if not tensors:
        raise ConversionError("the state dict holds no parameters")
    write_safetensors(output_path, tensors)
    return tensors, skipped


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("input", help="detectron2 checkpoint (.pkl or .pth)")
    parser.add_argument("output", help="output .safetensors")
    parser.add_argument("--strip", default="", help="key prefix to remove (e.g. 'module.')")
    args = parser.parse_args()
    try:
        tensors, skipped = convert(args.input, args.output, strip=args.strip)
    except (ConversionError, OSError, zipfile.BadZipFile) as e:
        print(f"{args.input}: {e}", file=sys.stderr)
        return 1
    if skipped:
        print(f"skipped {len(skipped)} non-parameters: {', '.join(skipped)}")
    print(f"wrote {len(tensors)} tensors to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
