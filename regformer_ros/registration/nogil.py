"""The compiled network run with Python's GIL released.

torch's AOTInductor runner (``AOTIModelPackageLoader.run`` / ``boxed_run``) holds the GIL for
the whole forward pass: 110-140 ms of the pair graph on a real HDL-64E scan on 2 cores, during
which no other Python thread of the process runs (measured: a 1 ms Python ticker stalled
119 ms; with this module 4.8 ms). In the node that thread is the executor that takes the
clouds off DDS: it froze for the length of every network pass, clouds piled up in the reader
queue, and the worker then took a stale scan. Eager PyTorch releases the GIL inside each op;
small_gicp holds it only for its short calls.

This module is a small C++ extension (built once with ``torch.utils.cpp_extension``, about a
minute, by ``regformer compile`` or the first load that finds it missing) whose ``run``
releases the GIL around the same ``AOTIModelPackageLoader::run``: the same graphs, the same
output (``CompiledNetwork.verify`` checks it against eager at every load). Without a C++
compiler (or ninja) the runner keeps the GIL, and the log says so.

    ext = load_extension(cache_dir, build=True)   # the module, or None
    model = NoGilModel(aoti_model, ext, package_path)
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from pathlib import Path
from typing import Any, Callable, Optional

import torch
import torch.utils._pytree as pytree

__all__ = ["SOURCE", "extension_dir", "load_extension", "NoGilModel"]

SOURCE = r"""
#include <torch/extension.h>
#include <torch/csrc/inductor/aoti_package/model_package_loader.h>
#include <memory>
#include <string>
#include <vector>

// One AOTInductor package, run with the GIL released.
struct NoGilLoader {
  std::unique_ptr<torch::inductor::AOTIModelPackageLoader> loader;
  explicit NoGilLoader(const std::string& path)
      : loader(new torch::inductor::AOTIModelPackageLoader(path, "model", false, 1, -1)) {}
  std::vector<at::Tensor> run(const std::vector<at::Tensor>& inputs) {
    pybind11::gil_scoped_release release;
    return loader->run(inputs);
  }
};

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  pybind11::class_<NoGilLoader>(m, "NoGilLoader")
      .def(pybind11::init<const std::string&>())
      .def("run", &NoGilLoader::run);
}
"""


def _key() -> str:
    h = hashlib.sha256((SOURCE + torch.__version__).encode()).hexdigest()[:12]
    return f"regformer_aoti_nogil_{h}"


def extension_dir(cache_dir: Path) -> Path:
    """Where the extension for this torch version lives under the compiled-network cache."""
    return Path(cache_dir) / "nogil" / _key()


def _import(path: Path) -> Any:
    spec = importlib.util.spec_from_file_location(_key(), str(path))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def load_extension(cache_dir: Path, build: bool = False,
                   progress: Callable[[str], None] = lambda text: None) -> Optional[Any]:
    """The built extension module, or None (not built and ``build`` is False, or the build
    failed: no compiler / ninja). ``build`` compiles it when missing (about a minute)."""
    d = extension_dir(cache_dir)
    so = d / f"{_key()}.so"
    if so.is_file():
        try:
            return _import(so)
        except (ImportError, OSError) as exc:
            progress(f"the no-GIL runner in {d} does not load ({exc}); rebuilding")
    if not build:
        return None
    from torch.utils.cpp_extension import load_inline
    d.mkdir(parents=True, exist_ok=True)
    progress("building the no-GIL runner of the compiled network (about a minute, once per "
             "torch version) ...")
    # ninja comes with the environment (requirements.txt): its bin folder may not be on PATH
    path = os.environ.get("PATH", "")
    os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + path
    try:
        load_inline(_key(), cpp_sources=[SOURCE], build_directory=str(d),
                    extra_cflags=["-O2"], verbose=False)
    except Exception as exc:  # noqa: BLE001 - no compiler / ninja: run with the GIL held
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        progress(f"the no-GIL runner could not be built ({type(exc).__name__}: {first[:200]}); "
                 "the compiled network runs holding the GIL")
        return None
    finally:
        os.environ["PATH"] = path
    return _import(so) if so.is_file() else None


class NoGilModel:
    """An ``aoti_load_package`` model called like the original (same arguments, same output
    structure), run by the extension with the GIL released.

    Args:
        model: the ``AOTICompiledModel`` of the package (its call spec flattens the inputs
            and rebuilds the outputs).
        ext: the module from :func:`load_extension`.
        package_path: the ``.pt2`` file the model was loaded from.
    """

    def __init__(self, model: Any, ext: Any, package_path: Path):
        self._out_spec = pytree.treespec_loads(model.loader.get_call_spec()[1])
        self._runner = ext.NoGilLoader(str(package_path))

    def __call__(self, *args: torch.Tensor) -> Any:
        flat = [x for x in pytree.tree_flatten((args, {}))[0] if isinstance(x, torch.Tensor)]
        return pytree.tree_unflatten(self._runner.run(flat), self._out_spec)
