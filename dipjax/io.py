"""H5MD trajectories, observables and checkpoints (h5py, host-side).

Trajectory layout (H5MD 1.1, https://www.nongnu.org/h5md/h5md.html):

    /h5md                      attrs version = [1, 1]; author/ (name), creator/ (name "dipjax", version)
    /particles/all/box         attrs dimension = 3, boundary = periodic x3, or periodic, periodic, none
                               with walls; edges/{value (T, 3), step (T,), time (T,)}
    /particles/all/position    {value (T, N, 3), step (T,) int64, time (T,) float64}
    /particles/all/velocity    {value (T, N, 3), step, time}
    /observables/<name>        {value, error, step, time}  (written whole, overwritten if present)
    /observables/in_scan/<key> {value (T, ...), step, time}: means of quantities sampled inside the
                               time-step scan over each save interval (count/ holds the samples per
                               interval); attrs sample_every (written by `dipjax run --sample-every`)
    /parameters                attrs dipjax_version, length_unit, time_unit, velocity_unit;
                               scene/ (one attribute per Scene field); user/ (the `parameters` dict)

Lengths are in sphere radii a, times in eta / (eps E0^2), velocities in eps a E0^2 / eta; the
datasets carry no H5MD `unit` attribute because these are not physical units a reader could
convert (MDAnalysis reads the files with ``convert_units=False``). The box edges are stored as a
time-dependent element (one row per frame), which H5MD allows and MDAnalysis requires.

Every `TrajectoryWriter.append` flushes the file, so a run that is killed leaves a readable file
with all frames appended so far. Checkpoints are separate small HDF5 files written to a temporary
file and moved into place with `os.replace`, so an interruption leaves either the old or the new
checkpoint, never a broken one.
"""
from __future__ import annotations

import dataclasses
import os
import tempfile
from typing import Any

import h5py
import jax.numpy as jnp
import numpy as np

import dipjax
from dipjax.scene import Scene

H5MD_VERSION = (1, 1)
PARTICLE_GROUP = "particles/all"
IN_SCAN_GROUP = "observables/in_scan"
UNITS = dict(length_unit="sphere radius a", time_unit="eta / (eps E0^2)",
             velocity_unit="eps a E0^2 / eta")
_TRACED = tuple(f.name for f in dataclasses.fields(Scene) if not f.metadata.get("static"))
_STATIC = tuple(f.name for f in dataclasses.fields(Scene) if f.metadata.get("static"))
_CASTS = {"int": int, "float": float, "bool": bool, "str": str}


# ----------------------------------------------------------------------------- Scene <-> dict
def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """Every Scene field by name: traced fields as NumPy arrays (dtype kept), static ones as is."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(Scene):
        v = getattr(scene, f.name)
        out[f.name] = np.asarray(v) if f.name in _TRACED else v
    return out


def _with_mesh_dtype(d) -> dict[str, Any]:
    """A stored scene dict with mesh_dtype: scenes written before the field existed ran their mesh in
    their dtype."""
    return dict(d) if "mesh_dtype" in d or "dtype" not in d else {**d, "mesh_dtype": d["dtype"]}


def scene_from_dict(d: dict[str, Any]) -> Scene:
    """Rebuild the Scene from `scene_to_dict` output (or what HDF5 gives back), without re-tuning.

    Traced fields become jax arrays of the stored dtype; static fields are cast back to the Python
    types of the dataclass (int, float, bool, str; grid to a tuple of ints).
    """
    names = {f.name for f in dataclasses.fields(Scene)}
    d = _with_mesh_dtype(d)
    missing, extra = names - set(d), set(d) - names
    if missing or extra:
        raise ValueError(f"scene dict does not match the Scene fields: missing {sorted(missing)}, "
                         f"unexpected {sorted(extra)}")
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(Scene):
        v = d[f.name]
        if f.name in _TRACED:
            kwargs[f.name] = jnp.asarray(np.asarray(v))
        elif f.type == "tuple":
            kwargs[f.name] = tuple(int(g) for g in np.asarray(v).reshape(-1).tolist())
        elif f.type in _CASTS:
            v = v.decode() if isinstance(v, bytes) else v
            kwargs[f.name] = _CASTS[f.type](v.item() if isinstance(v, np.generic) else v)
        else:  # pragma: no cover - a new Scene field type must be taught here
            raise TypeError(f"Scene field {f.name!r} has type {f.type!r} that io does not know")
    return Scene(**kwargs)


# ----------------------------------------------------------------------------- attributes
def _write_attrs(group: h5py.Group, d: dict[str, Any], where: str) -> None:
    """Store a dict as HDF5 attributes of `group`; nested dicts become subgroups."""
    for key, value in d.items():
        if not isinstance(key, str) or not key or "/" in key:
            raise ValueError(f"{where}: key {key!r} is not allowed: keys must be non-empty strings "
                             "without '/'")
        if isinstance(value, dict):
            if key in group:
                del group[key]
            _write_attrs(group.create_group(key), value, f"{where}/{key}")
            continue
        if value is None:
            raise TypeError(f"{where}: {key}=None cannot be stored in HDF5; omit it or use a value")
        if isinstance(value, str):
            group.attrs[key] = value
            continue
        arr = np.asarray(value)
        if arr.dtype.kind == "U":
            group.attrs[key] = [str(s) for s in arr.reshape(-1)] if arr.ndim else str(arr)
        elif arr.dtype.kind in "biufc":
            group.attrs[key] = arr
        else:
            raise TypeError(f"{where}: {key}={value!r} of type {type(value).__name__} cannot be stored; "
                            "use numbers, strings, bools, arrays or lists of them, or dicts")


def _read_attrs(group: h5py.Group, python_scalars: bool = True) -> dict[str, Any]:
    """Inverse of `_write_attrs`: string arrays become lists of str, and numpy scalars Python
    scalars (unless python_scalars=False, which keeps their dtype, as the Scene's traced fields need)."""
    out: dict[str, Any] = {}
    for key, value in group.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        elif isinstance(value, np.ndarray) and value.dtype.kind in "OSU":
            value = [v.decode() if isinstance(v, bytes) else str(v) for v in value.reshape(-1)]
        elif isinstance(value, np.generic) and python_scalars:
            value = value.item()
        out[key] = value
    for key, sub in group.items():
        if isinstance(sub, h5py.Group):
            out[key] = _read_attrs(sub, python_scalars)
    return out


# ----------------------------------------------------------------------------- trajectories
def _time_series(parent: h5py.Group, name: str, shape: tuple[int, ...], dtype) -> h5py.Group:
    """An empty, resizable H5MD time-dependent element {value, step, time}."""
    g = parent.create_group(name)
    itemsize = np.dtype(dtype).itemsize * max(1, int(np.prod(shape)))
    frames = int(np.clip((1 << 16) // itemsize, 1, 256))  # ~64 kB chunks
    g.create_dataset("value", shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                     chunks=(frames, *shape))
    g.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(256,))
    g.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(256,))
    return g


def _push(g: h5py.Group, step: int, time: float, value: np.ndarray) -> None:
    t = g["step"].shape[0]
    for name in ("value", "step", "time"):
        g[name].resize(t + 1, axis=0)
    g["value"][t] = value
    g["step"][t] = step
    g["time"][t] = time


class TrajectoryWriter:
    """Writes an H5MD trajectory for `scene` (see the module docstring for the layout).

    mode "w" creates (or truncates) `path`; mode "a" reopens an existing dipjax trajectory to
    append frames (resume), checking that it was written for the same Scene; "a" on a missing file
    creates it. `parameters` (a dict of numbers, strings, arrays or nested dicts) is stored under
    /parameters/user. Positions and velocities are stored in the Scene's dtype.
    """

    def __init__(self, path, scene: Scene, *, parameters: dict | None = None, mode: str = "w",
                 author: str | None = None, run_id: str | None = None):
        if mode not in ("w", "a"):
            raise ValueError(f"mode={mode!r} is not allowed: use 'w' (new file) or 'a' (append)")
        if parameters is not None and not isinstance(parameters, dict):
            raise TypeError(f"parameters must be a dict or None, not {type(parameters).__name__}")
        self.path = os.fspath(path)
        self.scene = scene
        self.n = int(scene.n)
        self.dtype = np.dtype(scene.dtype)
        self.run_id = run_id
        if mode == "a" and os.path.exists(self.path):
            self._file = open_h5(self.path, "r+")
            self._check_existing()
            if parameters:
                _write_attrs(self._file.require_group("parameters/user"), parameters, "parameters")
        else:
            self._file = h5py.File(self.path, "w")
            self._create(parameters or {}, author)
        self._file.flush()

    # -- layout
    def _create(self, parameters: dict, author: str | None) -> None:
        f = self._file
        h5md = f.create_group("h5md")
        h5md.attrs["version"] = np.asarray(H5MD_VERSION, dtype=np.int32)
        h5md.create_group("author").attrs["name"] = author or os.environ.get("USER", "unknown")
        creator = h5md.create_group("creator")
        creator.attrs["name"] = "dipjax"
        creator.attrs["version"] = dipjax.__version__
        part = f.create_group(PARTICLE_GROUP)
        box = part.create_group("box")
        box.attrs["dimension"] = np.int32(3)
        boundary = ["periodic", "periodic", "none" if self.scene.walls else "periodic"]
        box.attrs.create("boundary", boundary, dtype=h5py.string_dtype())
        _time_series(box, "edges", (3,), np.float64)
        _time_series(part, "position", (self.n, 3), self.dtype)
        _time_series(part, "velocity", (self.n, 3), self.dtype)
        params = f.create_group("parameters")
        params.attrs["dipjax_version"] = dipjax.__version__
        if self.run_id is not None:
            params.attrs["run_id"] = self.run_id
        for k, v in UNITS.items():
            params.attrs[k] = v
        _write_attrs(params.create_group("scene"), scene_to_dict(self.scene), "scene")
        _write_attrs(params.create_group("user"), parameters, "parameters")

    def _check_existing(self) -> None:
        f = self._file
        try:
            value = f[PARTICLE_GROUP + "/position/value"]
            stored = _read_attrs(f["parameters/scene"], python_scalars=False)
        except KeyError:
            self._file.close()
            raise ValueError(f"{self.path!r} is not a dipjax H5MD trajectory; mode='a' needs one") from None
        stored = _with_mesh_dtype(stored)
        shape = value.shape  # read before closing: a closed file's datasets cannot be read
        if shape[1:] != (self.n, 3):
            self._file.close()
            raise ValueError(f"{self.path!r} holds {shape[1]} particles, the scene has n={self.n}")
        mine = scene_to_dict(self.scene)
        differing = [f"{k} is {stored.get(k)!r} there and {v!r} here" for k, v in mine.items()
                     if not np.array_equal(np.asarray(stored.get(k)), np.asarray(v))]
        if differing:
            self._file.close()
            raise ValueError(f"{self.path!r} was written for a different scene: " + "; ".join(differing))
        stored_id = f["parameters"].attrs.get("run_id")
        if self.run_id is not None and stored_id is not None and _text(stored_id) != self.run_id:
            self._file.close()
            raise ValueError(f"{self.path!r} belongs to run {_text(stored_id)}, not {self.run_id}")

    # -- writing
    @property
    def last_step(self) -> int | None:
        s = self._file[PARTICLE_GROUP + "/position/step"]
        return int(s[-1]) if s.shape[0] else None

    def append(self, step: int, time: float, positions, velocities) -> None:
        """Append one frame: positions and velocities of shape (N, 3). Flushes the file.

        Steps must increase strictly (use `truncate_to_step` before resuming an old file).
        """
        pos = np.asarray(positions, dtype=self.dtype)
        vel = np.asarray(velocities, dtype=self.dtype)
        for name, a in (("positions", pos), ("velocities", vel)):
            if a.shape != (self.n, 3):
                raise ValueError(f"{name} has shape {a.shape}; expected ({self.n}, 3)")
        step = int(step)
        last = self.last_step
        if last is not None and step <= last:
            raise ValueError(f"step={step} is not allowed: it must exceed the last stored step {last} "
                             "(call truncate_to_step first when resuming)")
        part = self._file[PARTICLE_GROUP]
        _push(part["box/edges"], step, float(time), np.asarray(self.scene.box, dtype=np.float64))
        _push(part["position"], step, float(time), pos)
        _push(part["velocity"], step, float(time), vel)
        self._file.flush()

    def append_samples(self, step: int, time: float, means: dict, sample_every: int) -> None:
        """Append one save interval's in-scan sample means to /observables/in_scan/<key> (means:
        {key: array, "count": int}, the interval starting at `step`). Flushed with the frames."""
        g = self._file.require_group(IN_SCAN_GROUP)
        g.attrs["sample_every"] = int(sample_every)
        for key, value in means.items():
            value = np.asarray(value)
            if key not in g:
                _time_series(g, key, value.shape, value.dtype)
            _push(g[key], int(step), float(time), value)

    def write_observable(self, name: str, value, error=None, step=None, time=None) -> None:
        """Write /observables/<name>/{value, error, step, time} (those given), replacing old ones."""
        if not isinstance(name, str) or not name or "/" in name:
            raise ValueError(f"name={name!r} is not allowed: a non-empty string without '/'")
        obs = self._file.require_group("observables")
        if name in obs:
            del obs[name]
        g = obs.create_group(name)
        g.create_dataset("value", data=np.asarray(value))
        for key, v in (("error", error), ("step", step), ("time", time)):
            if v is not None:
                g.create_dataset(key, data=np.asarray(v, dtype=np.int64 if key == "step" else None))
        self._file.flush()

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if self._file.id.valid:
            self._file.close()

    def __enter__(self) -> "TrajectoryWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _text(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def open_h5(path, mode: str = "r") -> h5py.File:
    """h5py.File, with one-line ValueErrors for a file that is not (or no longer) valid HDF5, or that
    another process holds open for writing (HDF5's file lock)."""
    try:
        return h5py.File(os.fspath(path), mode)
    except FileNotFoundError:
        raise
    except OSError as exc:
        message = str(exc).splitlines()[0]
        if "unable to lock file" in message:
            raise ValueError(f"{os.fspath(path)} is open for writing in another process (a run still going?): "
                             "wait until it ends, or read it as it is with HDF5_USE_FILE_LOCKING=FALSE") from None
        raise ValueError(f"{os.fspath(path)} cannot be opened as HDF5 (corrupted or not HDF5: {message})") from None


def file_kind(path) -> str:
    """What `path` holds: "missing", "dipjax" (a dipjax trajectory), or a short description of a
    foreign file ("not HDF5", or "HDF5 holding: a, b, ...")."""
    path = os.fspath(path)
    if not os.path.exists(path):
        return "missing"
    if not h5py.is_hdf5(path):
        return "not HDF5"
    try:
        with h5py.File(path, "r") as f:
            if "h5md" in f and PARTICLE_GROUP + "/position/value" in f and "parameters/scene" in f:
                return "dipjax"
            return "HDF5 holding: " + (", ".join(sorted(f.keys())[:5]) or "nothing")
    except OSError:
        return "unreadable HDF5"


def _require_run(f: h5py.File, path) -> None:
    for name in ("h5md", PARTICLE_GROUP + "/position/value", "parameters/scene"):
        if name not in f:
            raise ValueError(f"{os.fspath(path)} is not a dipjax H5MD trajectory (no /{name})")


def read_run_id(path) -> str | None:
    """The run id stored in a dipjax trajectory (None for files written before run ids)."""
    with open_h5(path) as f:
        _require_run(f, path)
        v = f["parameters"].attrs.get("run_id")
        return None if v is None else _text(v)


def last_step(path) -> int | None:
    """The step of the last stored frame of a dipjax trajectory (None if it has no frame)."""
    with open_h5(path) as f:
        _require_run(f, path)
        s = f[PARTICLE_GROUP + "/position/step"]
        return int(s[-1]) if s.shape[0] else None


def scene_differences(a: Scene, b: Scene) -> list[str]:
    """'field: A there, B here' for every Scene field in which a and b differ."""
    da, db = scene_to_dict(a), scene_to_dict(b)
    return [f"{k} is {_show(da[k])} there and {_show(db[k])} here" for k in da
            if np.asarray(da[k]).shape != np.asarray(db[k]).shape or not np.array_equal(da[k], db[k])]


def _show(v) -> str:
    a = np.asarray(v)
    return repr(a.tolist()) if a.dtype.kind in "biufc" else repr(v)


def read_trajectory(path) -> dict[str, Any]:
    """Read a dipjax H5MD file.

    Returns positions (T, N, 3), velocities (T, N, 3), steps (T,), times (T,), box (3,) (the last
    frame's edges, or the scene box if no frame), boundary (3 strings), parameters (dict with
    "scene", "user", "dipjax_version" and the unit strings) and scene (the Scene).
    """
    with open_h5(path) as f:
        _require_run(f, path)
        part = f[PARTICLE_GROUP]
        params = _read_attrs(f["parameters"])
        params["scene"] = _read_attrs(f["parameters/scene"], python_scalars=False)
        scene = scene_from_dict(params["scene"])
        edges = part["box/edges/value"][()]
        out = dict(
            positions=part["position/value"][()],
            velocities=part["velocity/value"][()],
            steps=part["position/step"][()],
            times=part["position/time"][()],
            box=edges[-1] if len(edges) else np.asarray(scene.box, dtype=np.float64),
            boundary=[b.decode() if isinstance(b, bytes) else str(b) for b in part["box"].attrs["boundary"]],
            parameters=params,
            scene=scene,
        )
    return out


def read_observables(path) -> dict[str, dict[str, Any]]:
    """{name: {"value", "error", "step", "time"}} from /observables (missing entries are None)."""
    out: dict[str, dict[str, Any]] = {}
    with h5py.File(os.fspath(path), "r") as f:
        if "observables" not in f:
            return out
        for name, g in f["observables"].items():
            out[name] = {k: (g[k][()] if k in g else None) for k in ("value", "error", "step", "time")}
    return out


def truncate_to_step(path, step: int) -> int:
    """Drop every trajectory frame with step > `step` (all time-dependent elements under
    /particles and the in-scan samples). Observables, written whole, are left alone (see drop_analysis). Returns the
    number of frames kept."""
    step = int(step)
    kept = None
    with open_h5(path, "r+") as f:
        _require_run(f, path)
        groups: list[h5py.Group] = []
        for top in ("particles", IN_SCAN_GROUP):
            if top in f:
                f[top].visititems(lambda _, obj: groups.append(obj)
                                  if isinstance(obj, h5py.Group) and {"value", "step"} <= set(obj) else None)
        for g in groups:
            steps = g["step"][()]
            keep = int(np.count_nonzero(steps <= step))
            if not np.all(steps[:keep] <= step):
                raise ValueError(f"{g.name}/step is not increasing; cannot truncate {path!r}")
            for name in ("value", "step", "time"):
                if name in g:
                    g[name].resize(keep, axis=0)
            if g.name.startswith("/particles"):   # the in-scan series have no interval after the last frame
                kept = keep if kept is None else min(kept, keep)
        f.flush()
    return 0 if kept is None else kept


def drop_analysis(path) -> list[str]:
    """Remove the /observables that `analyze` wrote (not the in-scan samples, which are frames):
    after a resume appends frames they would describe fewer frames than the file holds. Returns the
    names removed."""
    with open_h5(path, "r+") as f:
        _require_run(f, path)
        names = [k for k in f.get("observables", {}) if f"observables/{k}" != IN_SCAN_GROUP]
        for k in names:
            del f["observables"][k]
    return names


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(path, arrays: dict[str, np.ndarray], attrs: dict[str, Any]) -> None:
    """Write arrays (stored bit for bit, dtype and shape kept) and attrs to `path` atomically.

    The file is written next to `path` under a temporary name, synced to disk and moved over
    `path` with os.replace, so a crash leaves the previous checkpoint intact.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("arrays")
            for name, a in arrays.items():
                if not isinstance(name, str) or not name or "/" in name:
                    raise ValueError(f"array name {name!r} is not allowed: a non-empty string without '/'")
                a = np.asarray(a)
                if a.dtype.kind not in "biufc":
                    raise TypeError(f"array {name!r} has dtype {a.dtype}; only numeric/bool arrays are stored")
                g.create_dataset(name, data=a)
            _write_attrs(f.create_group("attrs"), attrs, "attrs")
            f.attrs["dipjax_version"] = dipjax.__version__
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    try:  # persist the rename itself (POSIX); harmless where directories cannot be opened
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def load_checkpoint(path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, attrs) as given to `save_checkpoint`; arrays come back with identical bits."""
    with open_h5(path) as f:
        if "arrays" not in f or "attrs" not in f:
            raise ValueError(f"{os.fspath(path)} is not a dipjax checkpoint (no /arrays and /attrs)")
        arrays = {name: d[()] for name, d in f["arrays"].items()}
        arrays = {k: (v if isinstance(v, np.ndarray) else np.asarray(v, dtype=f["arrays"][k].dtype))
                  for k, v in arrays.items()}
        attrs = _read_attrs(f["attrs"])
    return arrays, attrs
