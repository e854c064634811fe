"""Trajectory output: a crash-safe HDF5 file, an XDMF index for ParaView, atomic JSON.

A run's folder holds

* ``trajectory.h5`` — every frame (:class:`TrajectoryWriter`);
* ``trajectory.xdmf`` — an XDMF 3 index of that file (a temporal collection with one
  grid per frame) that ParaView and VisIt open directly;
* small JSON files written with :func:`write_json_atomic`;
* ``.trajectory.lock`` — an empty file a live writer holds an ``flock`` on.

Layout of ``trajectory.h5`` (F frames, N particles, d dimensions):

========================= ============= ==================================================
name                      shape         contents
========================= ============= ==================================================
``time``                  ``(F,)``      frame times (s)
``position``              ``(F, N, d)`` positions (m)
``velocity``              ``(F, N, d)`` velocities (m/s)
``pressure``              ``(F, N)``    pressures (Pa)
``kind``                  ``(N,)``      int32 kind codes (:data:`jaxmps.state.KIND_NAMES`)
``material``              ``(N,)``      int32 material indices
``connectivity``          ``(N,)``      int32 ``0 … N-1``: one vertex cell per particle,
                                        the XDMF ``Polyvertex`` topology
``diagnostics/<key>``     ``(F,)``      one dataset per per-frame diagnostic
========================= ============= ==================================================

File attributes: ``spec``, ``params``, ``info`` and ``kind_names`` (JSON strings),
``scene`` (name), ``frames_complete`` (int, updated after every write) and
``format_version``.

The per-particle frame datasets are float32, or float64 when the scene's state is
float64, chunked one frame per chunk and resizable along F; ``time`` and the
diagnostics are chunked 256 frames per chunk (a one-value chunk would cost more in
index than in data).

Crash safety. The file is created with ``libver="latest"`` and closed again; the
first :meth:`TrajectoryWriter.write` reopens it, adds the diagnostic datasets (their
names are known only then) and switches it to single-writer/multiple-reader (SWMR)
mode, in which HDF5 orders its metadata writes so that the file on disk is
consistent at every instant; every ``write`` ends with a flush. What this guarantees:

* If the process dies (``kill -9``, out of memory, a crash, ``os._exit``) the file
  opens with ``h5py.File(path, "r", libver="latest", swmr=True)`` — which
  :func:`read_trajectory` does — and holds every frame of every completed ``write``;
  ``frames_complete`` counts them. Frames of a ``write`` cut short can be partly
  present beyond ``frames_complete``; :func:`read_trajectory` ignores them.
* Another process can read the file while the run goes on (SWMR readers).
* A file left by a dead writer still carries HDF5's "open for writing" mark, so a
  plain ``h5py.File(path)`` refuses it; open it with ``swmr=True`` as above, clear the
  mark with ``h5clear -s trajectory.h5``, or resume with ``resume_frames``, which
  rewrites the file cleanly. :meth:`TrajectoryWriter.close` clears the mark.
* A second writer on the same folder is refused while the first lives (an ``flock``
  on ``.trajectory.lock``, POSIX only), so a resume cannot cut a live run's file.
* Not guaranteed: a power cut or kernel crash (the writer flushes to the operating
  system but does not ``fsync`` the HDF5 file).

The XDMF index is rewritten after every ``write`` through a temporary file and
``os.replace``, so it is never half-written; it may lag the HDF5 file by one write.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import tempfile
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import h5py
import numpy as np

try:
    import fcntl
except ImportError:  # not POSIX: the folder lock is skipped
    fcntl = None

from .state import KIND_NAMES

H5_NAME = "trajectory.h5"
XDMF_NAME = "trajectory.xdmf"
LOCK_NAME = ".trajectory.lock"
FORMAT_VERSION = 1
FRAME_FIELDS = ("time", "position", "velocity", "pressure")
_SCALAR_CHUNK = 256


# --------------------------------------------------------------------------- JSON


def _jsonable(obj: Any) -> Any:
    """``obj`` with numpy/JAX scalars and arrays, tuples, paths and dataclasses made JSON types."""
    if isinstance(obj, dict):
        return {_json_key(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (str, bool, int, float)) or obj is None:
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj))
    if hasattr(obj, "__array__"):  # JAX arrays and other array-likes
        return np.asarray(obj).tolist()
    raise TypeError(f"cannot write a {type(obj).__name__} as JSON ({obj!r}); convert it to a number, "
                    "string, list or dict first")


def _json_key(key):
    if isinstance(key, np.generic):
        key = key.item()
    if isinstance(key, (str, int, float, bool)) or key is None:
        return key
    raise TypeError(f"JSON object keys must be strings or numbers, got {type(key).__name__} {key!r}")


def _dumps(obj, indent=None) -> str:
    return json.dumps(_jsonable(obj), indent=indent)


def prepare_output_folder(out_dir) -> Path:
    """Creates ``out_dir`` (and its parents) and checks that it can be written → the folder's ``Path``.

    Called before a run, a sweep or a fit starts, so that a folder that cannot be made is an error
    then, not after the work when the first file is written.

    Raises:
        ValueError: naming the folder and why.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"output folder {str(out)!r}: cannot create it ({e.strerror}); choose a folder you can "
                         f"write to") from e
    if not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"output folder {str(out)!r}: not writable; choose a folder you can write to")
    return out


@contextlib.contextmanager
def atomic_file(path, suffix: str = ".tmp"):
    """Yields a temporary path beside ``path``; on success it replaces ``path`` atomically.

    On an error the temporary file is removed and ``path`` is left as it was, so a
    kill at any moment leaves either the old file or the new one, never half of one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes files private; outputs are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _write_text_atomic(path: Path, text: str) -> None:
    with atomic_file(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())


def write_json_atomic(path, obj) -> Path:
    """Writes ``obj`` as JSON to ``path`` so that ``path`` is never half-written.

    The text goes to a temporary file in the same folder, is flushed to disk, and
    replaces ``path`` with ``os.replace`` (atomic on POSIX and Windows). numpy and
    JAX scalars and arrays, tuples, paths and dataclasses are converted; NaN and
    infinities are written as ``NaN``/``Infinity`` (Python's json convention).

    Args:
        path: destination file; its folder is created if missing.
        obj: a JSON-like structure.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        TypeError: for a value that has no JSON form (naming its type).
    """
    path = Path(path)
    _write_text_atomic(path, _dumps(obj, indent=2) + "\n")
    return path


# --------------------------------------------------------------------------- HDF5


def _open_read(path: Path) -> h5py.File:
    """Opens an HDF5 file for reading: as an SWMR reader (works on live and crashed runs), else plainly."""
    try:
        return h5py.File(path, "r", libver="latest", swmr=True)
    except OSError:
        return h5py.File(path, "r")


def _h5_path(out_dir_or_h5) -> Path:
    p = Path(out_dir_or_h5)
    if p.is_dir():
        p = p / H5_NAME
    if not p.is_file():
        raise FileNotFoundError(f"no trajectory file at {p}; give a run folder holding {H5_NAME} or the .h5 file")
    return p


def _lock_folder(out_dir: Path):
    """Takes an exclusive ``flock`` on ``out_dir/.trajectory.lock`` (released at close or process death)."""
    if fcntl is None:
        return None
    fh = open(out_dir / LOCK_NAME, "a")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        fh.close()
        raise RuntimeError(f"{out_dir} is being written by another live TrajectoryWriter (its lock "
                           f"{LOCK_NAME} is held); stop that run or choose another folder") from e
    return fh


def _float_dtype(dtype) -> np.dtype:
    return np.dtype(np.float64) if np.dtype(dtype) == np.float64 else np.dtype(np.float32)


class TrajectoryWriter:
    """Writes a run's frames into ``out_dir/trajectory.h5`` and keeps ``trajectory.xdmf`` in step.

    Pass it to :func:`jaxmps.rollout.simulate` as ``writer=``; it is also a context
    manager (``close`` on exit, also after an exception, keeping what was written).
    See the module docstring for the layout and what is guaranteed after a crash.

    Args:
        out_dir: run folder (created if missing). An existing ``trajectory.h5`` there is
            replaced unless ``resume_frames`` is given.
        scene: the :class:`~jaxmps.scenes.Scene` being run (its name, state, spec,
            params and info are recorded).
        resume_frames: resume after a crash or a stop: reopen the existing file and keep
            only its first ``resume_frames`` frames (every frame dataset is truncated),
            so the next ``write`` appends frame ``resume_frames``. A file left open by a
            dead writer is first rewritten cleanly (a copy of the kept frames).
        dtype: float dtype of the frame datasets; default float64 when the scene's
            state is float64, else float32. Ignored on resume (the file's dtype is kept).

    Raises:
        FileNotFoundError: ``resume_frames`` was given but there is no file to resume.
        ValueError: the file to resume holds another scene (different N, d or kinds),
            holds fewer complete frames than ``resume_frames``, or cannot be opened.
        RuntimeError: another live writer holds the folder (an ``flock`` on
            ``out_dir/.trajectory.lock``, released when its process ends, even by a crash).
    """

    def __init__(self, out_dir, scene, resume_frames: int | None = None, *, dtype=None):
        self.out_dir = Path(out_dir)
        self.h5_path = self.out_dir / H5_NAME
        self.xdmf_path = self.out_dir / XDMF_NAME
        self._scene_name = str(scene.name)
        kind = np.asarray(scene.state.kind, np.int32)
        material = np.asarray(scene.state.material, np.int32)
        position = np.asarray(scene.state.position)
        if position.ndim != 2 or position.shape[1] not in (2, 3) or kind.shape != (position.shape[0],):
            raise ValueError(f"scene {scene.name!r}: state.position has shape {position.shape} and state.kind "
                             f"{kind.shape}; expected [N, 2 or 3] and [N]")
        self.n_particles, self.dim = position.shape
        self._kind = kind
        self._f: h5py.File | None = None  # open from the first write on (closed before it)
        self._closed = False
        self._diag_keys: tuple[str, ...] | None = None
        self._warned_extra: set[str] = set()
        attrs = dict(
            spec=_dumps(dataclasses.asdict(scene.spec)),
            params=_dumps(scene.params.as_dict()),
            info=_dumps(scene.info),
            scene=self._scene_name,
            kind_names=_dumps({int(k): v for k, v in KIND_NAMES.items()}),
            format_version=np.int64(FORMAT_VERSION),
        )
        if resume_frames is not None and not self.h5_path.is_file():
            raise FileNotFoundError(f"resume_frames={resume_frames}: no {H5_NAME} in {self.out_dir} to resume; "
                                    "leave resume_frames unset to start a new run")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._lock = _lock_folder(self.out_dir)
        try:
            if resume_frames is None:
                self._dtype = _float_dtype(position.dtype if dtype is None else dtype)
                self._create(attrs, kind, material)
            else:
                self._resume(int(resume_frames), attrs)
            self._write_xdmf()
        except BaseException:
            self.close()
            raise

    # -- setup

    def _create(self, attrs, kind, material):
        n, d, dt = self.n_particles, self.dim, self._dtype
        f = h5py.File(self.h5_path, "w", libver="latest")
        try:
            f.create_dataset("time", shape=(0,), maxshape=(None,), chunks=(_SCALAR_CHUNK,), dtype=dt)
            for name in ("position", "velocity"):
                f.create_dataset(name, shape=(0, n, d), maxshape=(None, n, d), chunks=(1, n, d), dtype=dt)
            f.create_dataset("pressure", shape=(0, n), maxshape=(None, n), chunks=(1, n), dtype=dt)
            f.create_dataset("kind", data=kind)
            f.create_dataset("material", data=material)
            f.create_dataset("connectivity", data=np.arange(n, dtype=np.int32))
            f.create_group("diagnostics")
            for key, value in attrs.items():
                f.attrs[key] = value
            f.attrs["frames_complete"] = np.int64(0)
        finally:
            # Closed until the first write, so a crash before it leaves a clean, readable file.
            f.close()
        self._n = 0
        self._times = np.zeros(0, np.float64)

    def _resume(self, k: int, attrs):
        path = self.h5_path
        if k < 0:
            raise ValueError(f"resume_frames={k}: must be >= 0")
        try:
            src = _open_read(path)
        except OSError as e:
            raise ValueError(f"resume_frames={k}: {path} cannot be opened ({e}); a writer that died before its "
                             "first frame was complete leaves nothing to resume: start a new run") from e
        with src:
            self._check_compatible(src, k, attrs)
        try:
            f = h5py.File(path, "a", libver="latest")
        except OSError as e:
            if "consistency flags" not in str(e):
                raise ValueError(f"resume_frames={k}: {path} cannot be opened for appending ({e}); is a "
                                 "process outside jaxmps holding it open? Close it first") from e
            # Left open by a dead writer (HDF5's consistency mark is set): rewrite it cleanly.
            _rewrite_truncated(path, k)
            f = h5py.File(path, "a", libver="latest")
        try:
            for ds in _frame_datasets(f):
                ds.resize(k, axis=0)
            f.attrs.modify("frames_complete", np.int64(k))
            f.flush()
            self._dtype = f["position"].dtype
            self._times = np.asarray(f["time"][:k], np.float64)
            keys = tuple(f["diagnostics"].keys())
            if keys:
                self._diag_keys = keys
                f.swmr_mode = True
                self._f = f
            else:
                f.close()  # no write yet: reopened (and switched to SWMR) at the first write
        except BaseException:
            f.close()
            raise
        self._n = k

    def _check_compatible(self, src: h5py.File, k: int, attrs):
        where = f"resume_frames={k} from {self.h5_path}"
        missing = [name for name in (*FRAME_FIELDS, "kind") if name not in src]
        if missing:
            raise ValueError(f"{where}: the file lacks {missing}; it is not a jaxmps trajectory. "
                             "Start a new run instead (leave resume_frames unset)")
        shape = src["position"].shape
        if shape[1:] != (self.n_particles, self.dim):
            raise ValueError(f"{where}: the file holds {shape[1]} particles in {shape[2]}D but scene "
                             f"{self._scene_name!r} has {self.n_particles} particles in {self.dim}D; resume with the "
                             "scene that wrote the file, or start a new run in another folder")
        if not np.array_equal(src["kind"][()], self._kind):
            raise ValueError(f"{where}: the particle kinds differ from scene {self._scene_name!r}'s; resume with "
                             "the scene that wrote the file, or start a new run in another folder")
        complete = _frames_complete(src)
        if k > complete:
            raise ValueError(f"{where}: the file holds only {complete} complete frames; "
                             f"resume from at most resume_frames={complete}")
        for key in ("spec", "params"):
            if src.attrs.get(key) != attrs[key]:
                warnings.warn(f"{where}: the scene's {key} differs from the one recorded in the file; the file "
                              f"keeps the recorded {key}", stacklevel=3)

    # -- writing

    def write(self, frames: dict, diagnostics: dict | None = None) -> None:
        """Appends a chunk of frames and flushes it to disk.

        Args:
            frames: ``time [F]``, ``position [F, N, d]``, ``velocity [F, N, d]``,
                ``pressure [F, N]`` (numpy or JAX arrays; cast to the file's dtype).
            diagnostics: ``{name: [F]}`` per-frame diagnostics; the same names at every
                write (the datasets are created at the first).

        Raises:
            ValueError: a missing frame field, a shape that does not match the scene, or
                diagnostics whose names or length differ from the first write's.
            RuntimeError: the writer is closed.
        """
        if self._closed:
            raise RuntimeError(f"TrajectoryWriter for {self.h5_path} is closed; open a new one "
                               "(with resume_frames to append)")
        arrays = self._check_frames(frames)
        count = arrays["time"].shape[0]
        diags = self._check_diagnostics(diagnostics or {}, count)
        if self._f is None:
            self._f = h5py.File(self.h5_path, "a", libver="latest")
        f = self._f
        if self._diag_keys is None:
            for key, value in diags.items():
                f["diagnostics"].create_dataset(key, shape=(0,), maxshape=(None,), chunks=(_SCALAR_CHUNK,),
                                                dtype=value.dtype)
            self._diag_keys = tuple(diags)
            f.flush()
            f.swmr_mode = True  # every dataset exists now; from here the file on disk is always consistent
        if count == 0:
            return
        start, stop = self._n, self._n + count
        for name in FRAME_FIELDS:
            ds = f[name]
            ds.resize(stop, axis=0)
            ds[start:stop] = arrays[name]
        for key, value in diags.items():
            ds = f["diagnostics"][key]
            ds.resize(stop, axis=0)
            ds[start:stop] = value
        f.flush()
        f.attrs.modify("frames_complete", np.int64(stop))
        f.flush()
        self._n = stop
        self._times = np.concatenate([self._times, arrays["time"].astype(np.float64)])
        self._write_xdmf()

    def _check_frames(self, frames) -> dict:
        missing = [name for name in FRAME_FIELDS if name not in frames]
        if missing:
            raise ValueError(f"frames lacks {missing}; write() needs {list(FRAME_FIELDS)}")
        extra = set(frames) - set(FRAME_FIELDS) - self._warned_extra
        if extra:
            warnings.warn(f"TrajectoryWriter: frame fields {sorted(extra)} are not stored (the file holds "
                          f"{list(FRAME_FIELDS)})", stacklevel=3)
            self._warned_extra |= extra
        out = {name: np.asarray(frames[name], self._dtype) for name in FRAME_FIELDS}
        count = out["time"].shape[0] if out["time"].ndim == 1 else None
        n, d = self.n_particles, self.dim
        expected = dict(time=(count,), position=(count, n, d), velocity=(count, n, d), pressure=(count, n))
        for name, shape in expected.items():
            if count is None or out[name].shape != shape:
                raise ValueError(
                    f"frames[{name!r}] has shape {out[name].shape}; expected [F, ...] = "
                    f"time [F], position/velocity [F, {n}, {d}], pressure [F, {n}] for scene "
                    f"{self._scene_name!r} ({n} particles in {d}D), with one F for all fields")
        return out

    def _check_diagnostics(self, diagnostics, count) -> dict:
        diags = {str(k): np.asarray(v) for k, v in diagnostics.items()}
        for key, value in diags.items():
            if value.shape != (count,):
                raise ValueError(f"diagnostics[{key!r}] has shape {value.shape}; expected [{count}] "
                                 "(one value per frame of this write)")
            if value.dtype.kind not in "biuf":
                raise ValueError(f"diagnostics[{key!r}] has dtype {value.dtype}; give numbers")
        if self._diag_keys is not None:
            if set(diags) != set(self._diag_keys):
                raise ValueError(f"diagnostics names {sorted(diags)} differ from the first write's "
                                 f"{sorted(self._diag_keys)}; every write must give the same names")
            diags = {k: diags[k] for k in self._diag_keys}
        return diags

    @property
    def frames_written(self) -> int:
        """Frames in the file (complete writes only)."""
        return self._n

    def close(self) -> None:
        """Flushes and closes the file (idempotent); the file is then a plain HDF5 file."""
        self._closed = True
        try:
            if self._f is not None:
                try:
                    self._f.flush()
                finally:
                    self._f.close()
                    self._f = None
        finally:
            if getattr(self, "_lock", None) is not None:
                self._lock.close()  # releases the flock
                self._lock = None

    def __enter__(self) -> "TrajectoryWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- XDMF

    def _write_xdmf(self):
        text = xdmf_text(self.n_particles, self.dim, self._times, self._dtype, H5_NAME)
        _write_text_atomic(self.xdmf_path, text)


def _frame_datasets(f: h5py.File):
    out = [f[name] for name in FRAME_FIELDS if name in f]
    if "diagnostics" in f:
        out += [f["diagnostics"][k] for k in f["diagnostics"]]
    return out


def _frames_complete(f: h5py.File) -> int:
    """Complete frames: the ``frames_complete`` attribute, bounded by every frame dataset's length."""
    complete = int(f.attrs.get("frames_complete", f["time"].shape[0]))
    return min([complete] + [ds.shape[0] for ds in _frame_datasets(f)])


def _rewrite_truncated(path: Path, k: int) -> None:
    """Copies ``path`` with its frame datasets cut to ``k`` frames into a fresh file, then replaces it."""
    with atomic_file(path, ".resume.tmp") as tmp:
        with _open_read(path) as src, h5py.File(tmp, "w", libver="latest") as dst:
            def copy(name, obj):
                if isinstance(obj, h5py.Group):
                    dst.require_group(name)
                    return
                if obj.maxshape and obj.maxshape[0] is None:
                    ds = dst.create_dataset(name, shape=(k,) + obj.shape[1:], maxshape=obj.maxshape,
                                            chunks=obj.chunks, dtype=obj.dtype)
                    step = max(1, 2**26 // max(1, obj.dtype.itemsize * math.prod(obj.shape[1:])))
                    for i in range(0, k, step):
                        ds[i:min(k, i + step)] = obj[i:min(k, i + step)]
                else:
                    dst.create_dataset(name, data=obj[()])

            src.visititems(copy)
            for key, value in src.attrs.items():
                dst.attrs[key] = value
            dst.attrs["frames_complete"] = np.int64(k)


def read_trajectory(out_dir_or_h5, frames=None) -> dict:
    """Reads a trajectory written by :class:`TrajectoryWriter` (also of a live or crashed run).

    Args:
        out_dir_or_h5: a run folder holding ``trajectory.h5``, or the ``.h5`` file.
        frames: optional frame selection (a slice or an index array) to read only part
            of a long run; default every complete frame.

    Returns:
        dict with ``time [F]``, ``position [F, N, d]``, ``velocity [F, N, d]``,
        ``pressure [F, N]``, ``kind [N]``, ``material [N]``, ``diagnostics`` (``{name:
        [F]}``), ``frame_index [F]`` (indices of the frames read), the decoded attributes
        ``spec``, ``params``, ``info`` (dicts), ``kind_names`` (``{code: name}``),
        ``scene`` (str), ``frames_complete`` (int), and ``path`` (the ``.h5`` file).
        Only complete frames are returned (see the module docstring).

    Raises:
        FileNotFoundError: no trajectory file there.
    """
    path = _h5_path(out_dir_or_h5)
    with _open_read(path) as f:
        complete = _frames_complete(f)
        index = np.arange(complete)
        if frames is not None:
            index = index[frames] if isinstance(frames, slice) else np.asarray(frames, np.int64)
            if index.ndim != 1 or (index.size and (index.min() < -complete or index.max() >= complete)):
                raise IndexError(f"frames={frames!r} selects outside the {complete} complete frames of {path}")
            index = np.unique(np.where(index < 0, index + complete, index))

        def take(ds):
            if frames is None:
                return ds[:complete]
            return ds[index] if index.size else ds[:0]

        out = {name: take(f[name]) for name in FRAME_FIELDS}
        out["kind"] = f["kind"][()]
        out["material"] = f["material"][()] if "material" in f else np.zeros_like(out["kind"])
        out["diagnostics"] = {k: take(f["diagnostics"][k]) for k in f["diagnostics"]} if "diagnostics" in f else {}
        out["frame_index"] = index
        for key in ("spec", "params", "info"):
            out[key] = json.loads(f.attrs[key]) if key in f.attrs else {}
        names = json.loads(f.attrs["kind_names"]) if "kind_names" in f.attrs else KIND_NAMES
        out["kind_names"] = {int(k): v for k, v in names.items()}
        out["scene"] = str(f.attrs.get("scene", ""))
        out["frames_complete"] = complete
        out["path"] = path
    return out


# --------------------------------------------------------------------------- XDMF


def _number_type(dtype) -> tuple[str, int]:
    dtype = np.dtype(dtype)
    kinds = {"f": "Float", "i": "Int", "u": "UInt"}
    if dtype.kind not in kinds:
        raise ValueError(f"dtype {dtype} has no XDMF number type")
    name = kinds[dtype.kind]
    if dtype.itemsize == 1:
        name = {"Int": "Char", "UInt": "UChar"}.get(name, name)
    return name, dtype.itemsize


def _hdf5_item(h5: str, name: str, shape, dtype) -> str:
    nt, prec = _number_type(dtype)
    dims = " ".join(str(s) for s in shape)
    return f'<DataItem Dimensions="{dims}" NumberType="{nt}" Precision="{prec}" Format="HDF5">{h5}:/{name}</DataItem>'


def _slab(h5: str, name: str, frame: int, total: int, tail: tuple[int, ...], dtype) -> str:
    rank = 1 + len(tail)
    start = " ".join([str(frame)] + ["0"] * len(tail))
    stride = " ".join(["1"] * rank)
    count = " ".join(["1"] + [str(t) for t in tail])
    dims = " ".join(str(t) for t in tail)
    return (f'<DataItem ItemType="HyperSlab" Dimensions="{dims}" Type="HyperSlab">'
            f'<DataItem Dimensions="3 {rank}" NumberType="Int" Format="XML">{start} {stride} {count}</DataItem>'
            f'{_hdf5_item(h5, name, (total, *tail), dtype)}</DataItem>')


def xdmf_text(n: int, dim: int, times, dtype, h5: str = H5_NAME) -> str:
    """The XDMF 3 index of a trajectory file of ``len(times)`` frames.

    One ``Uniform`` grid per frame in a ``Temporal`` collection: ``Polyvertex``
    topology over ``/connectivity`` (one vertex cell per particle, which ParaView needs
    to draw points), ``XY``/``XYZ`` geometry as a ``HyperSlab`` of ``/position``, node
    attributes ``pressure`` (scalar), ``velocity`` (vector), ``kind`` and ``material``
    (whole arrays, the same every frame), and the frame's ``Time``. File references are
    relative (``trajectory.h5:/position``) so the folder can be moved.

    In 2D, ``velocity`` is the stored 2-component array: ParaView loads it as a
    2-component point array (colouring by magnitude or component works); for glyphs,
    which need 3 components, apply a Calculator ``velocity_X*iHat + velocity_Y*jHat``.
    (A ``Function`` DataItem padding a zero column is not read alike by every XDMF
    reader, and storing a padded copy would double the velocity data.)

    Args:
        n: particles N.
        dim: 2 or 3.
        times: ``[F]`` frame times.
        dtype: float dtype of the frame datasets.
        h5: HDF5 file name relative to the XDMF file.
    """
    times = np.asarray(times, np.float64)
    total = len(times)
    geometry = {2: "XY", 3: "XYZ"}[dim]
    static = (f'<Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1">'
              f'{_hdf5_item(h5, "connectivity", (n,), np.int32)}</Topology>')
    kind_attr = (f'<Attribute Name="kind" AttributeType="Scalar" Center="Node">'
                 f'{_hdf5_item(h5, "kind", (n,), np.int32)}</Attribute>'
                 f'<Attribute Name="material" AttributeType="Scalar" Center="Node">'
                 f'{_hdf5_item(h5, "material", (n,), np.int32)}</Attribute>')
    lines = ['<?xml version="1.0" encoding="utf-8"?>',
             '<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>',
             '<Xdmf Version="3.0" xmlns:xi="http://www.w3.org/2001/XInclude">',
             "<Domain>",
             '<Grid Name="trajectory" GridType="Collection" CollectionType="Temporal">']
    for i, t in enumerate(times):
        lines.append(
            f'<Grid Name="frame_{i:06d}" GridType="Uniform"><Time Value="{t:.17g}"/>{static}'
            f'<Geometry GeometryType="{geometry}">{_slab(h5, "position", i, total, (n, dim), dtype)}</Geometry>'
            f'<Attribute Name="pressure" AttributeType="Scalar" Center="Node">'
            f'{_slab(h5, "pressure", i, total, (n,), dtype)}</Attribute>'
            f'<Attribute Name="velocity" AttributeType="Vector" Center="Node">'
            f'{_slab(h5, "velocity", i, total, (n, dim), dtype)}</Attribute>'
            f'{kind_attr}</Grid>')
    lines += ["</Grid>", "</Domain>", "</Xdmf>", ""]
    return "\n".join(lines)


def _ints(text: str | None) -> list[int] | None:
    try:
        return [int(v) for v in (text or "").split()]
    except ValueError:
        return None


class _H5Files:
    """HDF5 files referenced by an XDMF file, opened once each for reading."""

    def __init__(self, base: Path):
        self.base = base
        self.files: dict[Path, h5py.File | None] = {}
        self.first: Path | None = None

    def get(self, name: str) -> tuple[h5py.File | None, Path]:
        path = (self.base / name).resolve()
        if path not in self.files:
            try:
                self.files[path] = _open_read(path) if path.is_file() else None
            except OSError:
                self.files[path] = None
            if self.first is None:
                self.first = path
        return self.files[path], path

    def close(self):
        for f in self.files.values():
            if f is not None:
                f.close()


def validate_xdmf(xdmf_path) -> list[str]:
    """Checks an XDMF index against the HDF5 data it points at.

    Checks that the file parses; that every ``Format="HDF5"`` DataItem names an
    existing dataset whose shape equals its ``Dimensions`` and whose dtype matches
    ``NumberType``/``Precision``; that every ``HyperSlab`` has a ``3 × rank`` selection
    that stays inside its source and selects as many values as its ``Dimensions``; that
    inline XML DataItems hold ``Dimensions`` values; that every grid's geometry,
    topology and node attributes agree on the number of points; and that the temporal
    collection has one grid per complete frame (``frames_complete``), grid ``i`` showing
    frame ``i`` at the recorded time.

    Args:
        xdmf_path: path of the ``.xdmf`` file.

    Returns:
        A list of problems, each a sentence naming where it is; empty when valid.
    """
    path = Path(xdmf_path)
    if not path.is_file():
        return [f"{path}: no such file"]
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        return [f"{path}: not well-formed XML ({e})"]
    problems: list[str] = []
    if root.tag != "Xdmf":
        problems.append(f"root element is <{root.tag}>, expected <Xdmf>")
    parents = {child: parent for parent in root.iter() for child in parent}

    def where(elem) -> str:
        parts = []
        while elem is not None:
            label = elem.tag
            if elem.get("Name"):
                label += f"[{elem.get('Name')}]"
            parts.append(label)
            elem = parents.get(elem)
        return "/".join(reversed(parts))

    files = _H5Files(path.parent)
    try:
        for item in root.iter("DataItem"):
            problems += _check_item(item, files, where)
        collection = root.find("./Domain/Grid[@CollectionType='Temporal']")
        if collection is None:
            problems.append("no temporal collection (Domain/Grid with CollectionType='Temporal')")
            grids = []
        else:
            grids = collection.findall("Grid")
        for grid in grids:
            problems += _check_grid(grid, where)
        h5_file, h5_path = (files.files.get(files.first), files.first) if files.first else files.get(
            path.with_suffix(".h5").name)
        if h5_file is None:
            problems.append(f"cannot open the trajectory file {h5_path} to compare frame counts")
        else:
            problems += _check_frames_against(grids, h5_file, h5_path)
    finally:
        files.close()
    return problems


def _dims(item, where) -> tuple[tuple[int, ...] | None, list[str]]:
    dims = _ints(item.get("Dimensions"))
    if not dims or any(d < 0 for d in dims):
        return None, [f"{where(item)}: Dimensions={item.get('Dimensions')!r} is not a list of sizes"]
    return tuple(dims), []


def _check_item(item, files: _H5Files, where) -> list[str]:
    dims, problems = _dims(item, where)
    if dims is None:
        return problems
    item_type = item.get("ItemType", "Uniform")
    fmt = item.get("Format", "XML")
    if item_type == "HyperSlab":
        children = item.findall("DataItem")
        if len(children) != 2:
            return [f"{where(item)}: a HyperSlab needs 2 DataItems (selection, source), found {len(children)}"]
        source_dims = _ints(children[1].get("Dimensions"))
        selection = _ints(children[0].text)
        if not source_dims or selection is None:
            return [f"{where(item)}: unreadable HyperSlab selection or source Dimensions"]
        rank = len(source_dims)
        if len(selection) != 3 * rank:
            return [f"{where(item)}: the selection holds {len(selection)} values; a rank-{rank} source needs "
                    f"3 × {rank} (start, stride, count)"]
        start, stride, count = selection[:rank], selection[rank:2 * rank], selection[2 * rank:]
        for axis in range(rank):
            if start[axis] < 0 or stride[axis] < 1 or count[axis] < 1:
                problems.append(f"{where(item)}: axis {axis} has start {start[axis]}, stride {stride[axis]}, "
                                f"count {count[axis]}; need start >= 0, stride >= 1, count >= 1")
            elif start[axis] + (count[axis] - 1) * stride[axis] >= source_dims[axis]:
                problems.append(f"{where(item)}: axis {axis} selects up to index "
                                f"{start[axis] + (count[axis] - 1) * stride[axis]} of a source of "
                                f"{source_dims[axis]}")
        if [c for c in count if c != 1] != [d for d in dims if d != 1]:
            problems.append(f"{where(item)}: Dimensions {' '.join(map(str, dims))} differ from the selected "
                            f"count {' '.join(map(str, count))}")
        return problems
    if item_type != "Uniform":
        return [f"{where(item)}: ItemType={item_type!r} is not checked by validate_xdmf"]
    if fmt == "XML":
        values = (item.text or "").split()
        if len(values) != math.prod(dims):
            problems.append(f"{where(item)}: holds {len(values)} values, Dimensions say {math.prod(dims)}")
        return problems
    if fmt != "HDF5":
        return [f"{where(item)}: Format={fmt!r} is not checked by validate_xdmf"]
    ref = (item.text or "").strip()
    file_name, sep, dataset = ref.rpartition(":")
    if not sep or not file_name or not dataset:
        return [f"{where(item)}: {ref!r} is not of the form file.h5:/dataset"]
    if Path(file_name).is_absolute():
        problems.append(f"{where(item)}: {file_name} is an absolute path; the folder cannot be moved")
    h5, h5_path = files.get(file_name)
    if h5 is None:
        return problems + [f"{where(item)}: {h5_path} is missing or not an HDF5 file"]
    if dataset not in h5 or not isinstance(h5[dataset], h5py.Dataset):
        return problems + [f"{where(item)}: {h5_path.name} has no dataset {dataset}"]
    ds = h5[dataset]
    if tuple(ds.shape) != dims:
        problems.append(f"{where(item)}: Dimensions {' '.join(map(str, dims))} but {h5_path.name}:{dataset} has "
                        f"shape {' '.join(map(str, ds.shape))}")
    try:
        expected = _number_type(ds.dtype)
    except ValueError:
        expected = None
    declared = (item.get("NumberType", "Float"), int(item.get("Precision", "4")))
    if expected is not None and declared != expected:
        problems.append(f"{where(item)}: NumberType/Precision {declared} but {h5_path.name}:{dataset} is "
                        f"{ds.dtype} {expected}")
    return problems


def _size(item) -> int | None:
    dims = _ints(item.get("Dimensions")) if item is not None else None
    return math.prod(dims) if dims else None


def _check_grid(grid, where) -> list[str]:
    problems = []
    topology, geometry = grid.find("Topology"), grid.find("Geometry")
    if topology is None or geometry is None:
        return [f"{where(grid)}: needs a Topology and a Geometry"]
    gtype = geometry.get("GeometryType", geometry.get("Type", "XYZ"))
    ncomp = {"XY": 2, "XYZ": 3}.get(gtype)
    size = _size(geometry.find("DataItem"))
    if ncomp is None:
        return [f"{where(geometry)}: GeometryType={gtype!r}; expected XY or XYZ"]
    if size is None or size % ncomp:
        return [f"{where(geometry)}: {size} values is not a whole number of {gtype} points"]
    points = size // ncomp
    elements = _ints(topology.get("NumberOfElements"))
    if not elements or elements[0] != points:
        problems.append(f"{where(topology)}: NumberOfElements={topology.get('NumberOfElements')} but the "
                        f"geometry has {points} points")
    for attr in grid.findall("Attribute"):
        values = _size(attr.find("DataItem"))
        atype = attr.get("AttributeType", attr.get("Type", "Scalar"))
        ok = values is not None and values % points == 0 if points else values == 0
        comps = values // points if ok and points else None
        if not ok or (atype == "Scalar" and comps != 1) or (atype == "Vector" and comps not in (2, 3)):
            problems.append(f"{where(attr)}: {values} values for {points} points does not fit a {atype} "
                            f"attribute")
    return problems


def _check_frames_against(grids, h5: h5py.File, h5_path: Path) -> list[str]:
    problems = []
    if "time" not in h5:
        return [f"{h5_path.name} has no time dataset"]
    complete = _frames_complete(h5)
    if len(grids) != complete:
        problems.append(f"the temporal collection has {len(grids)} grids but {h5_path.name} holds "
                        f"{complete} complete frames (frames_complete)")
    times = h5["time"][:min(len(grids), complete)]
    for i, grid in enumerate(grids[:len(times)]):
        time = grid.find("Time")
        try:
            value = float(time.get("Value")) if time is not None else None
        except (TypeError, ValueError):
            value = None
        if value is None:
            problems.append(f"grid {i} ({grid.get('Name')}): no readable Time value")
        elif not math.isclose(value, float(times[i]), rel_tol=1e-6, abs_tol=1e-12):
            problems.append(f"grid {i} ({grid.get('Name')}): Time {value} but time[{i}] = {float(times[i])}")
        slab = grid.find("Geometry/DataItem")
        if slab is not None and slab.get("ItemType") == "HyperSlab":
            selection = _ints(slab.find("DataItem").text) if slab.find("DataItem") is not None else None
            if selection and selection[0] != i:
                problems.append(f"grid {i} ({grid.get('Name')}): geometry shows frame {selection[0]}, not {i}")
    return problems
