"""Registration of the package's integrators with Mitsuba, per variant.

Why a registry: Mitsuba keeps one plugin table per variant, and the integrator classes subclass the
*current* variant's ``mi.SamplingIntegrator``, so they can only be imported once a variant is set
and must be imported afresh when it changes. Users often ``import bsblc_mi`` before
``mi.set_variant`` (the ``bsblc`` console script always does), so registering only at import would
leave XML scenes with "Plugin not found". :func:`register_integrators` therefore runs at import
(if a variant is set) and again from a ``mi.detail.add_variant_callback`` on every ``mi.set_variant``.

Behaviour per variant (the package needs a JIT variant: its light vertex cache and culling kernels
are Dr.Jit array programs):

* no variant set: nothing is registered; the callback registers on the first ``mi.set_variant``.
* ``llvm_*`` / ``cuda_*``: the real integrators are registered (``llvm_*`` only after
  :func:`bsblc_mi._llvm.check_llvm` passed).
* scalar variant, or an ``llvm_*`` variant with an unusable libLLVM: ``import bsblc_mi`` raises
  (:class:`UnsupportedVariantError` / :class:`~bsblc_mi._llvm.UnusableLLVMError`). After import, a
  ``mi.set_variant`` to such a variant logs instead (Info level for a scalar variant, Warn for a
  bad libLLVM, whose next kernel would abort the process; an exception in a variant callback
  would escape from ``mi.set_variant`` and skip the callbacks registered after ours) and registers
  stand-ins that raise the same error when instantiated, so ``<integrator type="lvc_bpt">`` says
  why instead of "Plugin not found". The integrators call :func:`require_jit_variant` in
  ``__init__``, which raises the same errors for direct instantiation.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
from typing import Callable, Dict, List, Optional, Tuple

import mitsuba as mi

from ._llvm import UnusableLLVMError, llvm_problem

#: Plugin name -> (module, class). A row whose module does not exist (yet) is skipped.
INTEGRATORS: Dict[str, Tuple[str, str]] = {
    "lvc_bpt": ("bsblc_mi.lvc_bpt", "LVCBPTIntegrator"),
    "bslc_bpt": ("bsblc_mi.bslc_bpt", "BSLCBPTIntegrator"),
}

#: Package modules that bind no variant-specific type at import. Every other loaded ``bsblc_mi.*``
#: module is dropped and imported afresh when the variant changes, so that helper modules the
#: integrators import (vertex records, BVHs, ...) are rebuilt with the new variant's types too.
VARIANT_INDEPENDENT_MODULES = frozenset({
    "bsblc_mi", "bsblc_mi._llvm", "bsblc_mi._native", "bsblc_mi.registry", "bsblc_mi.render",
    "bsblc_mi.cli", "bsblc_mi.__main__", "bsblc_mi.compare", "bsblc_mi.metrics",
    "bsblc_mi.testing",
})

SUPPORTED_VARIANTS_TEXT = ("the JIT variants llvm_ad_* and cuda_ad_* without polarization "
                           "(e.g. llvm_ad_rgb, llvm_ad_spectral, cuda_ad_rgb)")


class UnsupportedVariantError(ValueError):
    """bsblc_mi was used under a variant it does not support (a scalar or polarized one)."""


def is_jit_variant(variant: Optional[str]) -> bool:
    """Whether ``variant`` runs on a Dr.Jit backend (LLVM or CUDA)."""
    return variant is not None and variant.startswith(("llvm_", "cuda_"))


def integrators_run_on(variant: Optional[str]) -> bool:
    """Whether the package's integrators can run under ``variant`` (libLLVM aside): a JIT
    variant without polarization (their light vertex cache stores a spectrum per vertex, not a
    Mueller matrix)."""
    return is_jit_variant(variant) and "polarized" not in variant


def variant_problem(variant: Optional[str]) -> Optional[Tuple[type, str]]:
    """Why the package's integrators cannot run under ``variant``.

    Args:
        variant: A Mitsuba variant name; ``None`` means none is set.

    Returns:
        ``(exception class, message)``, or ``None`` when the variant is usable.
    """
    if variant is None:
        return UnsupportedVariantError, (
            "no Mitsuba variant is set; call mi.set_variant() with one of "
            f"{SUPPORTED_VARIANTS_TEXT}")
    if not is_jit_variant(variant):
        return UnsupportedVariantError, (
            f"bsblc_mi does not support the variant '{variant}'; its integrators need one of "
            f"{SUPPORTED_VARIANTS_TEXT}")
    if not integrators_run_on(variant):  # (a render failed inside Dr.Jit, saying nothing)
        return UnsupportedVariantError, (
            f"bsblc_mi does not support the polarized variant '{variant}': its integrators "
            f"carry unpolarized radiance; use one of {SUPPORTED_VARIANTS_TEXT}")
    if variant.startswith("llvm_"):
        problem = llvm_problem()
        if problem is not None:
            return UnusableLLVMError, problem
    return None


def require_jit_variant() -> str:
    """Check that the current variant can run the package's integrators.

    Integrators call this first in ``__init__``.

    Returns:
        The current variant name.

    Raises:
        UnsupportedVariantError: no variant or a scalar variant is set.
        UnusableLLVMError: an ``llvm_*`` variant is set but libLLVM is missing or too old.
    """
    variant = mi.variant()
    problem = variant_problem(variant)
    if problem is not None:
        raise problem[0](problem[1])
    return variant


def available_integrators() -> List[str]:
    """Names of the :data:`INTEGRATORS` whose module exists in this installation."""
    return [name for name, (module, _) in INTEGRATORS.items()
            if importlib.util.find_spec(module) is not None]


def _purge_variant_modules() -> None:
    """Forget the variant-dependent package modules so the next import rebuilds them."""
    for name in [m for m in sys.modules if m.startswith("bsblc_mi.")]:
        if name not in VARIANT_INDEPENDENT_MODULES:
            del sys.modules[name]


def integrator_class(name: str) -> type:
    """The class of integrator ``name``, built for the current variant.

    Args:
        name: A key of :data:`INTEGRATORS`.

    Returns:
        The class; its module is (re)imported if it was built for another variant.
    """
    module_name, class_name = INTEGRATORS[name]
    cls = getattr(importlib.import_module(module_name), class_name)
    if not issubclass(cls, mi.SamplingIntegrator):
        # Imported under another variant: its base class (and those of its helpers) is stale.
        _purge_variant_modules()
        sys.modules.pop(module_name, None)  # also when the module lives outside the package
        cls = getattr(importlib.import_module(module_name), class_name)
    return cls


def _raising_factory(error: type, message: str) -> Callable[[mi.Properties], mi.Integrator]:
    def factory(props: mi.Properties) -> mi.Integrator:
        raise error(message)
    return factory


def _real_factory(cls: type) -> Callable[[mi.Properties], mi.Integrator]:
    return lambda props: cls(props)


def register_integrators() -> List[str]:
    """Register the available integrators with Mitsuba under the current variant.

    Returns:
        The names registered with working factories (empty when no variant is set or the variant
        is unusable, in which case the stand-ins that raise were registered).

    Raises:
        UnsupportedVariantError, UnusableLLVMError: the variant is unusable (the stand-ins are
            registered before raising).
    """
    variant = mi.variant()
    if variant is None:
        return []
    names = available_integrators()
    problem = variant_problem(variant)
    if problem is not None:
        for name in names:
            mi.register_integrator(name, _raising_factory(*problem))
        raise problem[0](problem[1])
    for name in names:
        mi.register_integrator(name, _real_factory(integrator_class(name)))
    return names


def _on_variant_change(old: Optional[str], new: Optional[str]) -> None:
    """``mi.detail.add_variant_callback`` hook; must not raise (see the module docstring)."""
    try:
        register_integrators()
    except UnsupportedVariantError as e:
        # Harmless until used (the stand-ins raise then); tools may switch to a scalar variant
        # for image I/O, so only at Info level.
        mi.Log(mi.LogLevel.Info, f"bsblc_mi: integrators unavailable: {e}")
    except UnusableLLVMError as e:
        # The next kernel would abort the process: say so now. LogLevel.Error would raise inside
        # mi.Log; Warn reaches the user without raising.
        mi.Log(mi.LogLevel.Warn, f"bsblc_mi: integrators unavailable: {e}")
    except Exception as e:  # an integrator module failed to import: report, keep Mitsuba working
        mi.Log(mi.LogLevel.Warn,
               f"bsblc_mi: registering integrators for variant '{new}' failed: "
               f"{type(e).__name__}: {e}")


def install() -> None:
    """Register for the current variant (raising if unusable) and hook future variant changes.

    Called once by ``bsblc_mi/__init__.py``.
    """
    register_integrators()
    mi.detail.add_variant_callback(_on_variant_change)
