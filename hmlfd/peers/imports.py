"""Imports the peer learners (robomimic, LeRobot), which are optional: `make peers` installs them.

Both import torchvision at module level, and every torchvision that installs beside our CPU torch
fails to load its compiled operators; its import then stops at `torchvision::nms does not exist`,
where it registers fake kernels for operators it never defined. Neither library calls nms or
qnms (detection ops), so when, and only when, torchvision's own library fails to load we declare
the two schemas first and let the import go on. We chose this over torch 2.14 with its matching
torchvision, a 5.5 GB CUDA build, which would swap the torch every other part of hmlfd runs on.
"""

import contextlib
import importlib
import io
import os
import warnings

from hmlfd.errors import HmlfdError

INSTALL_HINT = "install the peer learners with `make peers` (robomimic 0.3.0, LeRobot 0.4.4)"
_schemas = []  # the torch.library.Library that holds the declared schemas lives as long as we do


def _declare_missing_torchvision_schemas() -> None:
    import importlib.util

    import torch

    spec = importlib.util.find_spec("torchvision")
    if spec is None or _schemas:
        return
    compiled = os.path.join(os.path.dirname(spec.origin), "_C.so")
    try:
        torch.ops.load_library(compiled)
        return  # torchvision's own operators are there: nothing to declare
    except (OSError, RuntimeError):
        pass
    library = torch.library.Library("torchvision", "FRAGMENT")
    for name in ("nms", "qnms"):
        library.define(f"{name}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _schemas.append(library)


def import_peer(module: str):
    """Imports `module` of a peer library (e.g. 'robomimic.utils.file_utils'), with a clear
    error that says how to install it when it is missing."""
    # offline by design: every dataset and checkpoint is local (read before the hub's client imports)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    _declare_missing_torchvision_schemas()
    # torchvision's "failed to load image extension" and robomimic's "no private macro file"
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        try:
            return importlib.import_module(module)
        except ImportError as e:
            raise HmlfdError(f"{module} does not import ({e}); {INSTALL_HINT}") from None


def peers_installed() -> bool:
    try:
        import_peer("robomimic.algo")
        import_peer("lerobot.policies.act.modeling_act")
    except HmlfdError:
        return False
    return True
