"""The ROS-free registration core: weights + device + preprocessing -> register(src, tgt).

    reg = Registrar.load()                       # shipped default weights, CPU
    res = reg.register(source_xyz, target_xyz)   # (N, 3|4), (M, 3|4) float arrays
    res.transform                                # (4, 4) float64 T_ts: p_t = R p_s + t

Weight files are ``torch.save`` dicts with the model config next to the state dict
(see ``save_weights``); training checkpoints load too. A missing, truncated or mismatching
file raises ``WeightsError`` with a one-line reason.
"""
from __future__ import annotations

import logging
import time
import weakref
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from ..model.projection import pad_batch, project
from ..model.regformer import RegFormer, RegFormerConfig
from .pipeline import InsufficientPointsError, clean_points  # noqa: F401 (re-exported)
from ..geometry import yaw_transform
from ..protocol import network_geometry, SensorConfig

log = logging.getLogger(__name__)

WEIGHTS_FORMAT = "regformer_ros.weights"
WEIGHTS_VERSION = 1
#: Weights shipped with the package (trained on the synthetic sequences; see the model card).
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "regformer_synthetic.pt"

PathLike = Union[str, Path]


class WeightsError(RuntimeError):
    """A weight file is missing, unreadable, truncated or does not fit the network."""


@dataclass
class RegistrationResult:
    """Result of one registration.

    Attributes:
        transform: (4, 4) float64 T_ts mapping source points into the target frame.
        levels: (4, 4, 4) float64 estimates of levels 3, 2, 1, 0 (the last equals transform).
        elapsed_ms: wall time of preprocessing + network (synchronised on CUDA).
        n_source, n_target: points handed to the network after cleaning.
    """

    transform: np.ndarray
    levels: np.ndarray
    elapsed_ms: float
    n_source: int
    n_target: int


def resolve_device(device: str) -> torch.device:
    """'cpu', 'cuda', 'cuda:N' or 'auto' -> torch.device; a clear error if CUDA is absent."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} requested but CUDA is not available "
                           f"(torch {torch.__version__}); use device 'cpu'")
    return dev


def weights_blob(model: RegFormer, meta: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """The weight format, its one home: format tag, version, model config, state dict (CPU)
    and meta. Training checkpoints are this blob plus the training state."""
    return {"format": WEIGHTS_FORMAT, "version": WEIGHTS_VERSION,
            "config": model.cfg.to_dict(),
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "meta": dict(meta or {})}


def save_weights(path: PathLike, model: RegFormer, meta: Optional[Dict[str, Any]] = None) -> None:
    """Write a self-describing weight file (``weights_blob``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(weights_blob(model, meta), path)


def read_weights(path: PathLike) -> Dict[str, Any]:
    """Load and check a weight file or training checkpoint -> dict with 'config', 'model'."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weight file not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, pickle garbage, wrong file type
        raise WeightsError(f"cannot read weight file {path} (truncated or not a torch file): "
                           f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                           ) from None
    if not isinstance(blob, dict) or "model" not in blob or "config" not in blob:
        raise WeightsError(f"{path} is not a regformer_ros weight file (no 'model' / 'config')")
    if blob.get("format", WEIGHTS_FORMAT) != WEIGHTS_FORMAT:
        raise WeightsError(f"{path}: unknown format {blob.get('format')!r}")
    return blob


def interpolate_weights(a: Dict[str, Any], b: Dict[str, Any], alpha: float) -> Dict[str, Any]:
    """Weight-space interpolation of two weight blobs (``read_weights``) of one network
    (WiSE-FT, Wortsman et al., CVPR 2022): theta = (1 - alpha) theta_A + alpha theta_B.

    Floating-point tensors are averaged in float32; other tensors (counts) are taken from B.
    The two must hold the same network (config without the sensor, tensor names and shapes);
    A's config is kept, its sensor geometry included (either is only the default image).
    Raises WeightsError otherwise, or for alpha outside [0, 1].
    """
    if not 0.0 <= alpha <= 1.0:
        raise WeightsError(f"alpha must be in [0, 1], got {alpha}")
    net = lambda blob: {k: v for k, v in blob["config"].items() if k != "sensor"}  # noqa: E731
    if net(a) != net(b):
        raise WeightsError("the two weight files hold different networks (configs differ)")
    ka, kb = set(a["model"]), set(b["model"])
    if ka != kb:
        raise WeightsError(f"the two weight files differ in tensors: {sorted(ka ^ kb)[:5]}")
    model = {}
    for k, tb in b["model"].items():
        ta = a["model"][k]
        if ta.shape != tb.shape:
            raise WeightsError(f"tensor {k}: shapes {tuple(ta.shape)} and {tuple(tb.shape)}")
        if tb.is_floating_point():
            model[k] = (1.0 - alpha) * ta.float() + alpha * tb.float()
        else:
            model[k] = tb.clone()
    meta = {"interpolated": {"alpha": alpha, "a": dict(a.get("meta", {})).get("data"),
                             "b_meta": dict(b.get("meta", {}))}}
    return {**{k: v for k, v in a.items() if k not in ("model", "meta")}, "model": model,
            "meta": meta}


def build_model(blob: Dict[str, Any], sensor: Optional[SensorConfig] = None,
                source: str = "weights") -> RegFormer:
    """Instantiate the network from a loaded weight dict, optionally for another LiDAR.

    ``sensor`` is the LiDAR's own geometry: the network then sees it through
    ``protocol.network_geometry`` (the trained image size over the LiDAR's FOV)."""
    try:
        cfg = RegFormerConfig.from_dict(dict(blob["config"]))
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"{source}: bad model config: {exc}") from None
    if sensor is not None:
        geometry = network_geometry(sensor, cfg.sensor)
        if geometry != cfg.sensor:
            try:
                cfg = replace(cfg, sensor=geometry)
            except ValueError as exc:
                raise WeightsError(f"{source}: sensor does not fit the network: {exc}") from None
    model = RegFormer(cfg)
    own = model.state_dict()
    theirs = blob["model"]
    missing = sorted(set(own) - set(theirs))
    unexpected = sorted(set(theirs) - set(own))
    shapes = [k for k in own if k in theirs and tuple(own[k].shape) != tuple(theirs[k].shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        if shapes:
            k = shapes[0]
            parts.append(f"{len(shapes)} with other shapes (e.g. {k}: file "
                         f"{tuple(theirs[k].shape)} vs network {tuple(own[k].shape)})")
        raise WeightsError(f"{source} does not match the network: " + "; ".join(parts))
    model.load_state_dict(theirs)
    return model


def flush_denormals() -> bool:
    """Flush denormal floats to zero (FTZ / DAZ) in the calling thread -> True if supported.

    The network's GELUs see inputs of |x| up to ~60 whose erf tail underflows into denormals,
    which cost x86 cores ~100 cycles each: on 2 cores this made the compiled BAT + heads 40
    instead of 32 ms (``regformer bench``), the gathering's GELU alone 10 ms instead of 1 ms.
    Results change only at the 1e-38 level. OpenMP worker threads take the setting from the
    thread that creates them, so call this in the inference thread before its first torch op
    (``Registrar`` does on construction; the node's worker thread does when it starts).
    """
    return bool(torch.set_flush_denormal(True))


class Registrar:
    """Registers pairs of scans with a RegFormer network on one device."""

    def __init__(self, model: RegFormer, device: str = "cpu", min_points: int = 100,
                 trained: bool = True, weights_path: Optional[Path] = None,
                 cache_size: int = 16, trained_sensor: Optional[SensorConfig] = None):
        self.device = resolve_device(device)
        if self.device.type == "cpu":
            flush_denormals()
        #: the AOTInductor-compiled graphs in use (``use_backend``), or None: eager PyTorch
        self.compiled = None
        self.backend_note = "network backend: eager PyTorch"
        #: milliseconds spent by the last encode / register_encoded calls, per stage:
        #: projection, encoder (both summed over the scans encoded), pair (BAT + heads)
        self.timing: Dict[str, float] = {"projection_ms": 0.0, "encoder_ms": 0.0, "pair_ms": 0.0}
        self.model = model.to(self.device).eval()
        self.min_points = int(min_points)
        self.trained = trained
        self.weights_path = weights_path
        #: the geometry the weights were trained for (stored with them)
        self.trained_sensor: SensorConfig = trained_sensor or model.cfg.sensor
        #: the LiDAR's own geometry where it is known (a preset, detection), else None
        self.lidar: Optional[SensorConfig] = None
        self._backend_args: Tuple[str, Optional[PathLike]] = ("auto", None)
        # Encoder outputs of the last scans, keyed by the identity of the array passed in. In
        # odometry each scan is first a source, then a target: its encoding is reused. Arrays
        # are treated as immutable once registered (clear_cache() after changing one in place).
        self.cache_size = int(cache_size)
        self._cache: "OrderedDict[int, Tuple[weakref.ref, list]]" = OrderedDict()
        #: the driving direction in the scans' frame, degrees about z (``set_heading``)
        self.heading_deg = 0.0
        self._to_network: Optional[np.ndarray] = None    # (4, 4) Rz(-heading), None at 0

    def set_heading(self, degrees: float) -> None:
        """Show the network its scans turned so that the driving direction is its +x.

        The weights learnt the motion of a car whose LiDAR looks forward: on a LiDAR mounted
        turned about z (the HDL-32E drive's points move at 124 deg), the network alone fails
        until its input is turned back (``odometry.heading``). ``encode`` turns the points by
        Rz(-degrees); estimates come back conjugated into the scans' own frame, so callers
        see no difference but accuracy. Changing it drops cached encodings (the pipeline's
        ``Scan.encoding`` records the heading it was made at). 0 turns nothing.

        Raises:
            ValueError: a non-finite angle.
        """
        degrees = float(degrees)
        if not np.isfinite(degrees):
            raise ValueError(f"heading must be a finite angle in degrees, got {degrees}")
        degrees = (degrees + 180.0) % 360.0 - 180.0
        if degrees == self.heading_deg:
            return
        self.heading_deg = degrees
        self._to_network = None if degrees == 0.0 else yaw_transform(-degrees)
        self.clear_cache()

    def _network_frame(self, cloud: np.ndarray) -> np.ndarray:
        """(N, 3) points in the scans' frame -> (N, 3) float32 in the network's frame."""
        if self._to_network is None:
            return cloud
        # a plain product: numpy's BLAS runs on one thread (``regformer_ros.blas``), so it
        # leaves no spinning threads beside the encoder (docs/speed/probes/heading_cost.py)
        return np.ascontiguousarray(cloud[:, :3] @ self._to_network[:3, :3].T.astype(np.float32),
                                    dtype=np.float32)

    def _scan_frame(self, levels: np.ndarray) -> np.ndarray:
        """(..., 4, 4) estimates in the network's frame -> the same in the scans' frame."""
        if self._to_network is None:
            return levels
        M = self._to_network
        return M.T @ levels @ M

    @property
    def sensor(self) -> SensorConfig:
        return self.model.cfg.sensor

    @property
    def backend(self) -> str:
        """'aoti' while compiled graphs are in use, else 'eager'."""
        return "eager" if self.compiled is None else "aoti"

    def compile_hint(self) -> str:
        """How to build the compiled network for the geometry in use (the weights' own, or
        the LiDAR ``adapt_to`` was given: the preset it is, if any)."""
        from ..protocol import SENSOR_PRESETS

        if self.lidar is None:
            return "`regformer compile` builds one, the network about 2x faster"
        names = [n for n, g in SENSOR_PRESETS.items() if g == self.lidar]
        if names:
            return (f"`regformer compile --sensor {names[0]}` builds one, the network about "
                    "2x faster")
        return ("this LiDAR is no preset: `regformer compile --sensor auto --bag BAG` builds "
                "one for the geometry detected in a recording of it, or name the sensor "
                "(sensor:=NAME) if it is one")

    def use_backend(self, backend: str = "auto", cache_dir: Optional[PathLike] = None,
                    progress=None, build: bool = True) -> str:
        """Choose how the network runs (``compiled.BACKENDS``) -> a line for the log.

        auto: the compiled artifact for these weights, sensor, torch and device if one is
        built (``regformer compile``), else eager; aoti: build it first if missing (4 minutes
        on a fresh 2-core machine, progress through ``progress``); eager: plain PyTorch. A
        loaded artifact is checked against the eager network first (``compiled.verify``); an
        artifact that is broken or disagrees is not used (auto: eager with a warning; aoti:
        CompiledError). ``build`` False: aoti builds nothing this time and acts as auto (the
        choice is kept, for a later ``adapt_to``).
        """
        from . import compiled as aot

        self._backend_args = (backend, cache_dir)
        if backend not in aot.BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(aot.BACKENDS)}, got {backend!r}")
        self.compiled = None
        if backend == "eager":
            return "network backend: eager PyTorch"
        if not build:
            backend = "auto"
        cache = Path(cache_dir) if cache_dir else None
        try:
            if backend == "aoti":   # builds what is missing: the graphs, the no-GIL runner
                aot.build(self.model, self.device, cache, **({"progress": progress} if progress else {}))
            net = aot.load(self.model, self.device, cache)
        except aot.CompiledError as exc:
            if backend == "aoti":
                raise
            log.warning("%s; using eager PyTorch", exc)
            return f"network backend: eager PyTorch (compiled artifact unusable: {exc})"
        if net is None:
            where, _ = aot.artifact_dir(self.model, self.device, cache)
            return ("network backend: eager PyTorch (no compiled network for these weights and "
                    f"this image at {where}; {self.compile_hint()})")
        self.compiled = net
        gil = ("runs without holding the GIL" if net.releases_gil else
               "holds the GIL while it runs: `regformer compile` builds the no-GIL runner")
        return (f"network backend: AOTInductor, {net.directory} (loaded in {net.load_s:.1f} s, "
                f"matches eager to {net.verify_diff:.1e}; {gil})")

    def adapt_to(self, lidar: SensorConfig, mount: Optional[np.ndarray] = None,
                 build: bool = True) -> str:
        """Project this LiDAR (its own geometry) the way the network needs it -> a log line.

        The network keeps its weights and its image size; its image spans the LiDAR's FOV
        (``protocol.network_geometry``). The backend is chosen again (a compiled artifact is
        built per geometry: ``regformer compile --sensor``); cached encodings are dropped.
        ``mount`` (3, 3): the LiDAR's mount rotation when scans are registered level.
        ``build`` False: never compile here (backend aoti acts as auto: an artifact built
        for this geometry, else eager), for callers that must not block for minutes.
        """
        rot = None if mount is None or np.allclose(mount, np.eye(3), atol=1e-9) else mount
        geometry = network_geometry(lidar, self.trained_sensor, rot)
        self.lidar = lidar
        same = geometry == self.sensor
        if not same:
            model = RegFormer(replace(self.model.cfg, sensor=geometry))
            model.load_state_dict(self.model.state_dict())
            self.model = model.to(self.device).eval()
            self.clear_cache()
            self.backend_note = self.use_backend(*self._backend_args, build=build)
        t = self.trained_sensor
        # trained for this image: the same size over the same elevations (a sensor of other
        # channels filling it is not told apart: the weights do not record the data's sensor)
        fits = (abs(geometry.fov_up_deg - t.fov_up_deg) < 0.5
                and abs(geometry.fov_down_deg - t.fov_down_deg) < 0.5)
        return (f"network image {geometry.height} x {geometry.width} over "
                f"{geometry.fov_up_deg:+.2f} to {geometry.fov_down_deg:+.2f} deg"
                + ("" if same else f" ({self.backend_note})")
                + ("" if fits else
                   f"; the weights were trained on images over {t.fov_up_deg:+.1f} to "
                   f"{t.fov_down_deg:+.1f} deg, not this sensor's: the network alone is less "
                   "accurate here (README, 'Sensors'); GICP refines and verifies every pair"))

    @classmethod
    def load(cls, weights: Optional[PathLike] = "default", device: str = "cpu",
             sensor: Optional[SensorConfig] = None, min_points: int = 100,
             allow_untrained: bool = True, seed: int = 0, cache_size: int = 16,
             backend: str = "auto", compiled_dir: Optional[PathLike] = None) -> "Registrar":
        """Load a registrar.

        Args:
            weights: a weight file, "default" for the shipped weights, or None / "untrained"
                for an untrained network (seeded; for tests and benchmarks).
            device: "cpu", "cuda", "cuda:N" or "auto".
            sensor: optional geometry of the LiDAR (a preset, detection). With weights, the
                network sees it through ``protocol.network_geometry`` (the trained image size
                over its FOV); an untrained network is built for it as it is.
            allow_untrained: with weights="default" and no shipped file, fall back to an
                untrained network with a warning (otherwise WeightsError).
            cache_size: scans whose encodings are kept for reuse (0 disables the cache).
            backend: "auto" (default: a compiled artifact if one is built), "eager" or "aoti"
                (build one if missing); see :meth:`use_backend`. The choice is logged.
            compiled_dir: cache folder of compiled artifacts (default ``compiled.default_cache_dir``).
        """
        if not str(device).startswith("cuda"):
            flush_denormals()   # before the first torch op creates this thread's OpenMP pool
        reg = cls._load(weights, device, sensor, min_points, allow_untrained, seed, cache_size)
        reg.lidar = sensor
        reg.backend_note = reg.use_backend(backend, compiled_dir)
        log.info(reg.backend_note)
        return reg

    @classmethod
    def _load(cls, weights, device, sensor, min_points, allow_untrained, seed, cache_size
              ) -> "Registrar":
        if isinstance(weights, str) and weights.lower() in ("untrained", "none", ""):
            weights = None
        if weights == "default":
            if DEFAULT_WEIGHTS.is_file():
                weights = DEFAULT_WEIGHTS
            elif allow_untrained:
                log.warning("no shipped weights at %s: using an UNTRAINED network "
                            "(poses will be meaningless)", DEFAULT_WEIGHTS)
                weights = None
            else:
                raise WeightsError(f"shipped weights missing: {DEFAULT_WEIGHTS}")
        if weights is None:
            torch.manual_seed(seed)
            cfg = RegFormerConfig() if sensor is None else RegFormerConfig(sensor=sensor)
            return cls(RegFormer(cfg), device, min_points, trained=False, cache_size=cache_size)
        path = Path(weights)
        blob = read_weights(path)
        model = build_model(blob, sensor, source=str(path))
        trained = bool((blob.get("meta") or {}).get("trained", True))
        try:
            trained_sensor = RegFormerConfig.from_dict(dict(blob["config"])).sensor
        except (TypeError, ValueError):
            trained_sensor = None
        return cls(model, device, min_points, trained=trained, weights_path=path,
                   cache_size=cache_size, trained_sensor=trained_sensor)

    def clean(self, points: np.ndarray, name: str = "scan") -> np.ndarray:
        """(N, 3+) array-like -> (N', 3) float32 of usable points (``pipeline.clean_points``)."""
        return clean_points(points, self.min_points, name)

    def clear_cache(self) -> None:
        """Forget the cached scan encodings."""
        self._cache.clear()

    # The cache below serves the array API only (``register(source, target)`` on bare arrays:
    # eval, benchmarks, custom pipelines), where a scan comes back as the same array object
    # for its next pair. The pipeline does not rely on it: a ``pipeline.Scan`` carries its
    # encoding explicitly (``Scan.encoding``).
    def _cached(self, arr) -> Optional[list]:
        hit = self._cache.get(id(arr))
        if hit is not None and hit[0]() is arr:
            self._cache.move_to_end(id(arr))
            return hit[1]
        return None

    def _remember(self, arr, feats: list) -> None:
        if self.cache_size <= 0:
            return
        try:
            ref = weakref.ref(arr)
        except TypeError:  # lists and other non-weakref-able inputs are not cached
            return
        self._cache[id(arr)] = (ref, feats)
        self._cache.move_to_end(id(arr))
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)

    @torch.inference_mode()
    def encode(self, clouds: Sequence[np.ndarray]) -> List[list]:
        """Encode cleaned scans in one batch -> per scan, the encoder's stage outputs.

        Args:
            clouds: K arrays (N_k, 3) float32, already cleaned (see :meth:`clean`).
        Returns:
            K encodings, each a list of per-stage tuples of (1, ...) tensors on the device,
            for :meth:`register_encoded`.
        """
        t0 = time.perf_counter()
        clouds = [self._network_frame(c) for c in clouds]
        if self.compiled is not None:      # batch of one: the compiled graphs' static shape
            imgs = [self.compiled.project(pad_batch([c], self.device)[0], self.sensor)
                    for c in clouds]
            t1 = time.perf_counter()
            out = [self.compiled.encode_images(img, mask) for img, mask in imgs]
        else:
            pts, valid = pad_batch(list(clouds), self.device)
            img, mask = project(pts, self.sensor, valid if len(clouds) > 1 else None)
            t1 = time.perf_counter()
            enc = self.model.encoder(img, mask)
            out = [[tuple(t[n:n + 1] for t in stage) for stage in enc] for n in range(len(clouds))]
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t2 = time.perf_counter()
        self.timing["projection_ms"] = (t1 - t0) * 1e3
        self.timing["encoder_ms"] = (t2 - t1) * 1e3
        return out

    @torch.inference_mode()
    def register_encoded(self, source_enc: list, target_enc: list) -> np.ndarray:
        """Two encodings -> (4, 4, 4) float64 estimates T_ts of levels 3, 2, 1, 0."""
        t0 = time.perf_counter()
        if self.compiled is not None:
            levels = self.compiled.pair(source_enc, target_enc)[0]
        else:
            out = self.model.forward_features(source_enc, target_enc)
            levels = torch.stack([T[0] for T in out.level_transforms()])
        levels = self._scan_frame(levels.double().cpu().numpy())
        self.timing["pair_ms"] = (time.perf_counter() - t0) * 1e3
        if not np.isfinite(levels).all():
            raise FloatingPointError("network produced a non-finite pose")
        return levels

    @torch.inference_mode()
    def register(self, source: np.ndarray, target: np.ndarray) -> RegistrationResult:
        """Estimate T_ts mapping ``source`` (N, 3|4) points into ``target``'s (M, 3|4) frame.

        The encoding of each input array is cached (``cache_size`` scans), so registering
        (a, b) then (c, a) encodes ``a`` once. (The pipeline keeps encodings on its Scan
        objects instead: ``regformer_ros.registration.pipeline``.)
        """
        t0 = time.perf_counter()
        src = self.clean(source, "source")
        tgt = self.clean(target, "target")
        feats = [self._cached(source), self._cached(target)]
        todo = [k for k, f in enumerate(feats) if f is None]
        if todo:
            clouds = [src, tgt]
            for k, enc in zip(todo, self.encode([clouds[k] for k in todo])):
                feats[k] = enc
                self._remember((source, target)[k], enc)
        levels = self.register_encoded(feats[0], feats[1])
        ms = (time.perf_counter() - t0) * 1e3
        return RegistrationResult(levels[-1].copy(), levels, ms, len(src), len(tgt))

    @torch.inference_mode()
    def register_batch(self, sources: Sequence[np.ndarray], targets: Sequence[np.ndarray]
                       ) -> Tuple[np.ndarray, float]:
        """Register several pairs in one forward pass -> ((B, 4, 4, 4) levels, ms per pair)."""
        t0 = time.perf_counter()
        srcs = [self._network_frame(self.clean(p, f"source[{i}]")) for i, p in enumerate(sources)]
        tgts = [self._network_frame(self.clean(p, f"target[{i}]")) for i, p in enumerate(targets)]
        s, vs = pad_batch(srcs, self.device)
        t, vt = pad_batch(tgts, self.device)
        out = self.model(s, t, vs, vt)
        levels = self._scan_frame(torch.stack(out.level_transforms(), 1).double().cpu().numpy())
        ms = (time.perf_counter() - t0) * 1e3 / max(len(srcs), 1)
        return levels, ms
