"""The network compiled ahead of time (``torch.export`` + AOTInductor), built once, reused.

After the cylindrical projection the network works on fixed-size grids (64 x 1792 for KITTI),
so its shapes are static: three graphs are exported for a batch of one scan,

    projection  points (1, N, 3), N dynamic               -> image (1, H, W, 3), mask (1, H, W)
    encoder     image, mask                               -> 4 stages x (feat, xyz, valid)
    pair        source stages, target stages (24 tensors) -> (1, 4, 4, 4) levels 3, 2, 1, 0

and compiled by AOTInductor into shared-library packages (``.pt2``). Building takes about 4
minutes on a fresh 2-core machine (240 s measured on a fresh clone, plus the no-GIL runner's
build); loading a built artifact about 3 s. Eager PyTorch stays the fall-back and the reference: every load
checks the compiled graphs against the eager network on a synthetic scan (``verify``).

Artifacts live in ``<cache>/compiled/<key>/`` (``default_cache_dir``); the key hashes the
weights, the network config (sensor included), the network's source code, the torch version,
the device and, on CPU,
the vector instruction set the kernels were generated for, so an artifact is never used with
other weights or on a CPU that cannot run it. Build one with ``regformer compile``.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn as nn

from ..model.projection import project
from ..model.regformer import RegFormer

log = logging.getLogger(__name__)

#: Layout version of a compiled artifact folder (bump when the graphs' signatures change).
COMPILED_FORMAT = 3
#: Point counts the compiled projection takes (others use the eager one).
PROJECTION_POINTS = (2, 4_000_000)
#: What ``Registrar.load(backend=...)`` / the node's ``backend`` parameter accept.
#: auto: a built artifact if there is one, else eager; aoti: build it if missing, then use it.
BACKENDS = ("auto", "eager", "aoti")
#: Largest difference (metres / rotation-matrix entries) between the compiled and the eager
#: transforms that ``verify`` accepts.
VERIFY_TOLERANCE = 1e-4
#: AOTInductor settings: freezing folds the weights into the graph as constants (and packs
#: them for the CPU GEMM kernels): 49 -> 42 ms for BAT + heads on 2 cores, same output to
#: 2e-6. (max_autotune measured no faster and took 4x as long to build.)
INDUCTOR_CONFIGS = {"freezing": True}
MANIFEST = "manifest.json"
PROJECTION_FILE = "projection.pt2"
ENCODER_FILE = "encoder.pt2"
PAIR_FILE = "pair.pt2"


class CompiledError(RuntimeError):
    """A compiled artifact cannot be built, loaded, or disagrees with the eager network."""


def default_cache_dir() -> Path:
    """``$REGFORMER_CACHE``, else ``$XDG_CACHE_HOME/regformer_ros``, else ``~/.cache/regformer_ros``."""
    env = os.environ.get("REGFORMER_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "regformer_ros"


#: CPU feature flags that decide which vector code the compiled kernels may use.
_ISA_FLAGS = ("avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw", "avx512vl",
              "avx512_vnni", "avx512_bf16", "avx512_fp16", "avx_vnni", "amx_tile", "amx_bf16",
              "amx_int8", "sve", "asimd")


def _cpu_isa() -> str:
    """The vector instruction set the kernels are built for: ATen's CPU capability and the
    CPU's vector feature flags. (Cheap: inductor's own ``pick_vec_isa`` compiles probe
    programs, 2.5 s at every start-up, artifact or not.)"""
    flags: set = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    return " ".join([torch.backends.cpu.get_cpu_capability(),
                     *sorted(f for f in _ISA_FLAGS if f in flags)])


def artifact_info(model: RegFormer, device: torch.device) -> dict:
    """What an artifact depends on (JSON-able); its hash is the artifact's key."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu", torch.float32 if t.is_floating_point() else t.dtype)
                 .contiguous().numpy().tobytes())
    code = hashlib.sha256()   # the network's source: a code change means a rebuild
    model_dir = Path(__file__).resolve().parents[1] / "model"
    for f in sorted(model_dir.glob("*.py")) + [Path(__file__)]:
        code.update(f.read_bytes())
    dev = device.type
    if device.type == "cuda":
        dev += f" {torch.cuda.get_device_name(device)} sm{''.join(map(str, torch.cuda.get_device_capability(device)))}"
    return {"format": COMPILED_FORMAT, "weights_sha256": h.hexdigest(),
            "code_sha256": code.hexdigest(),
            "config": model.cfg.to_dict(), "torch": torch.__version__, "device": dev,
            "isa": _cpu_isa() if device.type == "cpu" else "", "machine": platform.machine()}


def artifact_key(info: dict) -> str:
    return hashlib.sha256(json.dumps(info, sort_keys=True).encode()).hexdigest()[:20]


def cache_root(cache_dir: Optional[Path] = None) -> Path:
    """The cache folder in use: ``cache_dir``, else :func:`default_cache_dir`."""
    return Path(cache_dir or default_cache_dir())


def artifact_dir(model: RegFormer, device: torch.device, cache_dir: Optional[Path] = None
                 ) -> Tuple[Path, dict]:
    """-> (folder the artifact for this network and device lives in, its info)."""
    info = artifact_info(model, device)
    return cache_root(cache_dir) / "compiled" / artifact_key(info), info


class _ProjectionGraph(nn.Module):
    """points (1, N, 3) -> image (1, H, W, 3), mask (1, H, W) (``model.projection.project``)."""

    def __init__(self, model: RegFormer):
        super().__init__()
        self.sensor = model.cfg.sensor

    def forward(self, points: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        return project(points, self.sensor)


class _EncoderGraph(nn.Module):
    """image (1, H, W, 3), mask (1, H, W) -> the encoder's 4 x (feat, xyz, valid), flattened."""

    def __init__(self, model: RegFormer):
        super().__init__()
        self.encoder = model.encoder

    def forward(self, image: torch.Tensor, mask: torch.Tensor) -> Tuple[torch.Tensor, ...]:
        return tuple(t for stage in self.encoder(image, mask) for t in stage)


def _stages(flat: Sequence[torch.Tensor]) -> List[Tuple[torch.Tensor, ...]]:
    """12 flat tensors -> 4 stage tuples (feat, xyz, valid)."""
    return [tuple(flat[3 * i:3 * i + 3]) for i in range(4)]


class _PairGraph(nn.Module):
    """Source stages, target stages (24 tensors) -> (1, 4, 4, 4) T_ts of levels 3, 2, 1, 0."""

    def __init__(self, model: RegFormer):
        super().__init__()
        self.model = model

    def forward(self, *flat: torch.Tensor) -> torch.Tensor:
        out = self.model.forward_features(_stages(flat[:12]), _stages(flat[12:]))
        return torch.stack(out.level_transforms(), 1)


def example_points(model: RegFormer, device: torch.device, seed: int = 0
                   ) -> Tuple[torch.Tensor, torch.Tensor]:
    """A synthetic street scan and a moved copy: (1, N, 3) float32 each, on ``device``."""
    from ..data.simulate import synthetic_scan
    from ..geometry import euler_to_matrix

    tgt = synthetic_scan(60_000, model.cfg.sensor, seed)
    R = euler_to_matrix(0.0, 0.0, 0.05)
    src = (tgt @ R.T + np.array([1.0, 0.2, 0.0])).astype(np.float32)
    return tuple(torch.from_numpy(p)[None].to(device) for p in (src, tgt))


def example_images(model: RegFormer, device: torch.device, seed: int = 0
                   ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``example_points`` projected: (1, H, W, 3), (1, H, W) for the source, then the target."""
    src, tgt = example_points(model, device, seed)
    (img_s, m_s), (img_t, m_t) = (project(p, model.cfg.sensor) for p in (src, tgt))
    return img_s, m_s, img_t, m_t


def _log_progress(text: str) -> None:
    print(f"[compile] {text}", flush=True)


def build(model: RegFormer, device: torch.device, cache_dir: Optional[Path] = None,
          progress: Callable[[str], None] = _log_progress, force: bool = False) -> Path:
    """Export and compile both graphs for ``model`` on ``device`` -> the artifact folder,
    and the no-GIL runner (``nogil``) where it is missing.

    Written into a temporary folder and moved into place when complete (a killed build leaves
    nothing half-written behind). Reuses a complete artifact unless ``force``.
    """
    from .nogil import load_extension

    out = _build_graphs(model, device, cache_dir, progress, force)
    load_extension(cache_root(cache_dir), build=True, progress=progress)
    return out


def _build_graphs(model: RegFormer, device: torch.device, cache_dir: Optional[Path],
                  progress: Callable[[str], None], force: bool) -> Path:
    """The three graphs of :func:`build` -> the artifact folder."""
    out, info = artifact_dir(model, device, cache_dir)
    if (out / MANIFEST).is_file() and not force:
        progress(f"already built: {out}")
        return out
    from torch._inductor import aoti_compile_and_package

    model = model.to(device).eval()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        src, _ = example_points(model, device)
        img_s, m_s, img_t, m_t = example_images(model, device)
        t_start = time.perf_counter()
        graphs = {}
        n_points = torch.export.Dim("points", min=PROJECTION_POINTS[0], max=PROJECTION_POINTS[1])
        with torch.no_grad():
            enc = _EncoderGraph(model).eval()
            fs, ft = enc(img_s, m_s), enc(img_t, m_t)
            for name, mod, args, dyn, fname in (
                    ("projection", _ProjectionGraph(model).eval(), (src,), {"points": {1: n_points}},
                     PROJECTION_FILE),
                    ("encoder", enc, (img_s, m_s), None, ENCODER_FILE),
                    ("pair", _PairGraph(model).eval(), fs + ft, None, PAIR_FILE)):
                t0 = time.perf_counter()
                progress(f"{name}: torch.export ...")
                ep = torch.export.export(mod, tuple(args), dynamic_shapes=dyn, strict=False)
                progress(f"{name}: AOTInductor compile (about a minute on 2 cores) ...")
                aoti_compile_and_package(ep, package_path=str(tmp / fname),
                                         inductor_configs=dict(INDUCTOR_CONFIGS))
                graphs[name] = {"file": fname, "build_s": round(time.perf_counter() - t0, 1)}
                progress(f"{name}: done in {graphs[name]['build_s']:.0f} s")
        manifest = dict(info, graphs=graphs, built=time.strftime("%Y-%m-%dT%H:%M:%S"),
                        build_s=round(time.perf_counter() - t_start, 1),
                        torch_threads=torch.get_num_threads())
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except Exception as exc:  # export / C++ compiler failures: one clear line
        shutil.rmtree(tmp, ignore_errors=True)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise CompiledError(f"building the compiled network failed ({type(exc).__name__}: "
                            f"{first[:300]}); eager PyTorch still works (backend eager / auto)"
                            ) from exc
    except BaseException:   # interrupted: nothing half-written is left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    progress(f"built {out} in {manifest['build_s']:.0f} s")
    return out


class CompiledNetwork:
    """The three compiled graphs (projection, encoder, pair) of one network on one device,
    for a batch of one scan."""

    def __init__(self, directory: Path, device: torch.device, nogil_ext: Any = None):
        self.directory = Path(directory)
        self.device = device
        self.verify_diff = float("nan")   # set by ``load`` (the check against eager)
        try:
            self.manifest = json.loads((self.directory / MANIFEST).read_text())
        except (OSError, ValueError) as exc:
            raise CompiledError(f"{self.directory}: no readable {MANIFEST}: {exc}") from None
        from torch._inductor import aoti_load_package

        t0 = time.perf_counter()
        try:
            self._project = aoti_load_package(str(self.directory / PROJECTION_FILE))
            self._encoder = aoti_load_package(str(self.directory / ENCODER_FILE))
            self._pair = aoti_load_package(str(self.directory / PAIR_FILE))
        except Exception as exc:  # noqa: BLE001 - truncated / foreign package
            raise CompiledError(f"cannot load the compiled network in {self.directory}: "
                                f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                                ) from None
        # run without holding the GIL where the extension is built (``nogil``; verified
        # against eager by ``verify`` like the plain runner)
        self.releases_gil = False
        if nogil_ext is not None:
            from .nogil import NoGilModel
            try:
                self._project, self._encoder, self._pair = (
                    NoGilModel(m, nogil_ext, self.directory / f)
                    for m, f in ((self._project, PROJECTION_FILE), (self._encoder, ENCODER_FILE),
                                 (self._pair, PAIR_FILE)))
                self.releases_gil = True
            except Exception as exc:  # noqa: BLE001 - keep the runner that holds the GIL
                log.warning("the no-GIL runner failed to load the compiled network (%s: %s); "
                            "it runs holding the GIL", type(exc).__name__, exc)
        self.load_s = time.perf_counter() - t0

    def project(self, points: torch.Tensor, sensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """points (1, N, 3) -> image (1, H, W, 3), mask (1, H, W); eager outside
        ``PROJECTION_POINTS``."""
        if not PROJECTION_POINTS[0] <= points.shape[1] <= PROJECTION_POINTS[1]:
            return project(points, sensor)
        image, mask = self._project(points)
        return image, mask

    def encode_images(self, image: torch.Tensor, mask: torch.Tensor) -> List[Tuple[torch.Tensor, ...]]:
        """image (1, H, W, 3), mask (1, H, W) -> 4 stages of (feat, xyz, valid), batch 1."""
        return _stages(self._encoder(image, mask))

    def pair(self, source: Sequence[Tuple[torch.Tensor, ...]],
             target: Sequence[Tuple[torch.Tensor, ...]]) -> torch.Tensor:
        """Two encodings (batch 1) -> (1, 4, 4, 4) T_ts of levels 3, 2, 1, 0."""
        flat = [t for stage in source for t in stage] + [t for stage in target for t in stage]
        return self._pair(*flat)

    def verify(self, model: RegFormer, tolerance: float = VERIFY_TOLERANCE) -> float:
        """Compare with the eager network on a synthetic pair -> max |difference| of the
        level transforms; raises CompiledError above ``tolerance``."""
        src, tgt = example_points(model, self.device, seed=1)
        sensor = model.cfg.sensor
        with torch.inference_mode():
            ref_s, ref_t = model.encode(src), model.encode(tgt)
            ref = torch.stack(model.forward_features(ref_s, ref_t).level_transforms(), 1)
            got = self.pair(self.encode_images(*self.project(src, sensor)),
                            self.encode_images(*self.project(tgt, sensor)))
        diff = float((got - ref).abs().max())
        if not diff <= tolerance:  # NaN fails too
            raise CompiledError(f"compiled network in {self.directory} disagrees with the eager "
                                f"one: max difference {diff:.3g} > {tolerance:g}")
        return diff


def load(model: RegFormer, device: torch.device, cache_dir: Optional[Path] = None,
         verify: bool = True) -> Optional[CompiledNetwork]:
    """The compiled network for ``model`` on ``device`` if one is built, else None.

    Raises CompiledError for an artifact that is there but broken or disagrees with eager.
    """
    directory, _ = artifact_dir(model, device, cache_dir)
    if not (directory / MANIFEST).is_file():
        return None
    from .nogil import load_extension
    net = CompiledNetwork(directory, device, load_extension(cache_root(cache_dir)))
    if verify:
        net.verify_diff = net.verify(model)
    return net
