"""The ``bsblc`` command line (also ``python -m bsblc_mi``).

Subcommands: ``render`` (progressive rendering of a scene to an EXR with metadata), ``info``
(versions, libLLVM, available integrators), and, when :mod:`bsblc_mi.compare` exists, the ones its
``register_cli(subparsers)`` adds (each sets ``func``).

User errors (missing or malformed scene, unknown integrator, bad parameter values, unsupported
variant, unwritable output, ...) end with one line ``bsblc: error: ...`` on stderr and exit status
2 (1 for failures while rendering or writing), without a traceback; ``--debug`` shows it. The
helpers :func:`setup_variant`, :func:`parse_defines`, :func:`parse_params`, :func:`load_scene`,
:func:`make_integrator` and :func:`check_output_path` are meant for the other subcommands too.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import re
import sys
import tempfile
import traceback
from typing import Any, Dict, List, Optional, Sequence

import mitsuba as mi

from . import __version__
from ._llvm import UnusableLLVMError, check_llvm, llvm_problem, llvm_version
from .registry import (UnsupportedVariantError, available_integrators, integrators_run_on,
                       is_jit_variant, SUPPORTED_VARIANTS_TEXT)
from .render import PassInfo, render_progressive, write_exr

DEFAULT_VARIANT = "llvm_ad_rgb"
#: Exit status of user input errors (as argparse's own), of failures while running, of Ctrl-C.
EXIT_USAGE, EXIT_FAILURE, EXIT_INTERRUPTED = 2, 1, 130

_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]*$")
_SOURCE_TAG_RE = re.compile(r"\[[\w.]+\.(?:cpp|h|py):\d+\]\s*|\[PluginManager\]\s*"
                            r"|(?:At|While loading) dictionary node \"root\":\s*")


class CliError(Exception):
    """A user error: printed as ``bsblc: error: <message>``, exit status ``code``."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


def root_error(error: BaseException) -> BaseException:
    """The exception that caused ``error`` where ``error`` only wraps it: ``mi.render`` and
    Dr.Jit re-raise an error from inside a render (an unsupported emitter, ...) as one that says
    only "(see above)"."""
    seen = set()
    while (error.__cause__ is not None and "see above" in str(error)
           and id(error) not in seen):
        seen.add(id(error))
        error = error.__cause__
    return error


def clean_error_message(error: BaseException) -> str:
    """One line from an exception raised by Mitsuba, Dr.Jit or a Python plugin.

    Why: Mitsuba prefixes messages with source locations (``[parser.cpp:1718]``) and embeds the
    whole Python traceback when a Python plugin's constructor raises; users need the last line.
    """
    text = str(error)
    marker = "Traceback (most recent call last):"
    if marker in text:
        head, tail = text.split(marker, 1)
        lines = [ln.strip() for ln in tail.splitlines() if ln.strip()]
        text = head + (lines[-1] if lines else "")
    text = _SOURCE_TAG_RE.sub("", text)
    text = " ".join(ln.strip() for ln in text.splitlines() if ln.strip())
    return text or type(error).__name__


# ---------------------------------------------------------------------------------------------
# Helpers shared by the subcommands
# ---------------------------------------------------------------------------------------------

def setup_variant(variant: str) -> None:
    """Validate and set a JIT variant, checking libLLVM before any kernel can abort.

    Raises:
        CliError: unknown, scalar or unusable variant.
    """
    if variant not in mi.variants():
        jit = ", ".join(v for v in mi.variants() if is_jit_variant(v))
        raise CliError(f"unknown variant '{variant}' (available: {jit})")
    if not is_jit_variant(variant):
        raise CliError(str(UnsupportedVariantError(
            f"bsblc_mi does not support the variant '{variant}'; use one of "
            f"{SUPPORTED_VARIANTS_TEXT}")))
    if variant.startswith("llvm_"):
        try:
            check_llvm()  # before set_variant: its callbacks would only log a warning
        except UnusableLLVMError as e:
            raise CliError(str(e)) from e
    try:
        mi.set_variant(variant)
    except ImportError as e:  # e.g. the backend's library is missing
        problem = llvm_problem() if variant.startswith("llvm_") else None
        raise CliError(problem or f"cannot set variant '{variant}': "
                                  f"{clean_error_message(e)}") from e


def _split_key_value(text: str, option: str) -> tuple:
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not _KEY_RE.match(key):
        raise CliError(f"bad {option} '{text}': expected KEY=VALUE with KEY a name like max_depth")
    return key, value


def parse_defines(items: Optional[Sequence[str]]) -> Dict[str, str]:
    """``-D key=value`` items -> scene defaults for ``mi.load_file(path, **defaults)``."""
    return dict(_split_key_value(item, "-D") for item in items or [])


def parse_value(text: str) -> Any:
    """A ``--param`` value typed as bool (true/false), int, float, or else kept as a string."""
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_params(items: Optional[Sequence[str]]) -> Dict[str, Any]:
    """``--param key=value`` items -> typed plugin properties."""
    return {k: parse_value(v) for k, v in (_split_key_value(i, "--param") for i in items or [])}


def load_scene(path: str, defines: Dict[str, str]) -> mi.Scene:
    """Load a scene file with ``-D`` defaults; errors become one-line :class:`CliError`."""
    if not os.path.isfile(path):
        raise CliError(f"scene file not found: '{path}'")
    try:
        return mi.load_file(path, **defines)
    except (RuntimeError, ValueError, TypeError) as e:
        raise CliError(f"cannot load scene '{path}': {clean_error_message(e)}") from e


def make_integrator(name: str, params: Dict[str, Any]) -> mi.Integrator:
    """Instantiate any Mitsuba integrator plugin by name (``path``, ``ptracer``, ``lvc_bpt``...)."""
    try:
        integrator = mi.load_dict({"type": name, **params})
    except (RuntimeError, ValueError, TypeError) as e:
        message = clean_error_message(e)
        if "not found" in message and f'"{name}"' in message:
            known = ", ".join(available_integrators() + ["path", "ptracer", "volpath", "direct"])
            message = f"unknown integrator '{name}' (e.g. {known})"
        raise CliError(f"cannot create integrator '{name}': {message}") from e
    if not isinstance(integrator, mi.Integrator):
        raise CliError(f"'{name}' is a {type(integrator).__name__} plugin, not an integrator")
    return integrator


def check_output_path(path: str, suffix: str = ".exr") -> str:
    """Make sure ``path`` can be written before spending time on rendering.

    Creates missing parent directories. Returns the absolute path.
    """
    if not path.lower().endswith(suffix):
        raise CliError(f"output file '{path}' must end with {suffix}")
    full = os.path.abspath(path)
    if os.path.isdir(full):
        raise CliError(f"output '{path}' is a directory")
    try:
        os.makedirs(os.path.dirname(full), exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=os.path.dirname(full), prefix=".bsblc-probe-"):
            pass
    except FileExistsError as e:  # makedirs met a file where a directory should be
        raise CliError(f"cannot write output '{path}': '{e.filename}' is not a directory") from e
    except OSError as e:
        raise CliError(f"cannot write output '{path}': {e.strerror or e}") from e
    return full


# ---------------------------------------------------------------------------------------------
# Progress display
# ---------------------------------------------------------------------------------------------

class ProgressPrinter:
    """A progress bar on a terminal, else a log line per pass (at most one per second)."""

    BAR_WIDTH = 30
    LOG_INTERVAL_S = 1.0

    def __init__(self, stream: Optional[Any] = None, enabled: bool = True):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_log = -float("inf")

    def __call__(self, info: PassInfo) -> None:
        if not self.enabled:
            return
        fractions = []
        if info.spp_target:
            fractions.append(info.spp / info.spp_target)
        if info.time_budget:
            fractions.append(info.elapsed / info.time_budget)
        fraction = min(1.0, max(fractions)) if fractions else 0.0
        target = f"/{info.spp_target}" if info.spp_target else ""
        budget = f"/{info.time_budget:g}" if info.time_budget else ""
        text = f"{info.spp}{target} spp, {info.elapsed:.1f}{budget} s"
        if self.tty:
            filled = int(round(fraction * self.BAR_WIDTH))
            bar = "#" * filled + "." * (self.BAR_WIDTH - filled)
            self.stream.write(f"\r[{bar}] {fraction * 100:5.1f}% {text}   ")
        elif info.pass_index == 0 or info.elapsed - self._last_log >= self.LOG_INTERVAL_S:
            self._last_log = info.elapsed
            self.stream.write(f"bsblc: pass {info.pass_index + 1}: {text}\n")
        self.stream.flush()

    def finish(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def format_stats(stats: Dict[str, Any]) -> str:
    """``key=value`` summary of the integrator statistics, ``nonfinite_samples`` first."""
    keys = sorted(stats, key=lambda k: (k != "nonfinite_samples", k))
    return ", ".join(f"{k}={stats[k]:.4g}" if isinstance(stats[k], float) else f"{k}={stats[k]}"
                     for k in keys)


# ---------------------------------------------------------------------------------------------
# Subcommands
# ---------------------------------------------------------------------------------------------

def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{text}'")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{text}'")
    return value


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got '{text}'")
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got '{text}'")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got '{text}'")
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got '{text}'")
    return value


def _cmd_render(args: argparse.Namespace) -> int:
    defines = parse_defines(args.define)
    params = parse_params(args.param)
    if params and not args.integrator:
        raise CliError("--param needs --integrator (use -D for the scene's $parameters)")
    if not os.path.isfile(args.scene):
        raise CliError(f"scene file not found: '{args.scene}'")
    output = check_output_path(args.output)
    setup_variant(args.variant)

    scene = load_scene(args.scene, defines)
    integrator = make_integrator(args.integrator, params) if args.integrator else None
    if not 0 <= args.sensor < len(scene.sensors()):
        raise CliError(f"--sensor {args.sensor} out of range: the scene has "
                       f"{len(scene.sensors())} sensor(s)")

    printer = ProgressPrinter(enabled=not args.quiet)
    try:
        # (Ctrl-C ends the render after its pass, a second one at once: render_progressive)
        result = render_progressive(scene, integrator=integrator, sensor=args.sensor,
                                    spp=args.spp, time_budget=args.time,
                                    spp_per_pass=args.spp_per_pass, seed=args.seed,
                                    progress=printer)
    finally:
        printer.finish()
    if result.passes == 0:
        print("bsblc: interrupted before the first pass completed; nothing written",
              file=sys.stderr)
        return EXIT_INTERRUPTED

    name = args.integrator or result.integrator
    metadata = result.metadata(integrator=name, scene=os.path.abspath(args.scene),
                               defines=",".join(f"{k}={v}" for k, v in defines.items()),
                               command="bsblc " + " ".join(args.argv))
    try:
        write_exr(output, result.image, metadata, result.channels)
    except (OSError, ValueError) as e:
        raise CliError(f"cannot write '{args.output}': {clean_error_message(e)}",
                       EXIT_FAILURE) from e

    written = write_strategy_images(output, result, metadata)
    summary = (f"{result.spp} spp in {result.passes} passes, {result.time_s:.2f} s "
               f"(first pass {result.first_pass_s:.2f} s), integrator {name}")
    if result.interrupted:
        print(f"bsblc: interrupted: wrote the partial image ({summary}) to {args.output}",
              file=sys.stderr)
    else:
        print(f"bsblc: wrote {args.output}: {summary}")
    if written:
        print(f"bsblc: wrote {len(written)} strategy images as {strategy_image_path(output, '*')}")
    if result.stats:
        print(f"bsblc: stats: {format_stats(result.stats)}")
        nonfinite = result.stats.get("nonfinite_samples", 0)
        if isinstance(nonfinite, (int, float)) and nonfinite > 0:
            print(f"bsblc: warning: {nonfinite} non-finite samples were discarded",
                  file=sys.stderr)
    return EXIT_INTERRUPTED if result.interrupted else 0


def strategy_image_path(output: str, name: str) -> str:
    """``OUT.exr`` -> ``OUT.<name>.exr``: where a strategy image of ``OUT.exr`` is written."""
    stem, ext = os.path.splitext(output)
    return f"{stem}.{name}{ext or '.exr'}"


def write_strategy_images(output: str, result, metadata: dict) -> list:
    """Writes the render's per-strategy images (lvc_bpt / bslc_bpt with ``strategy_images`` or
    ``st_images`` on) next to ``output``, each with the render's metadata and its name."""
    written = []
    for name, image in result.strategy_images.items():
        path = strategy_image_path(output, name)
        channels = result.channels if len(result.channels) == image.shape[2] else None
        try:
            write_exr(path, image, {**metadata, "strategy": name}, channels)
        except (OSError, ValueError) as e:
            raise CliError(f"cannot write '{path}': {clean_error_message(e)}",
                           EXIT_FAILURE) from e
        written.append(path)
    return written


def _cmd_info(args: argparse.Namespace) -> int:
    import drjit as dr
    version = llvm_version()
    print(f"bsblc_mi {__version__}, mitsuba {mi.__version__}, drjit {dr.__version__}")
    print(f"libLLVM: {'.'.join(map(str, version)) if version else 'not found'}"
          + (f" (unusable: {llvm_problem()})" if llvm_problem() else ""))
    print("variants for the integrators: "
          + ", ".join(v for v in mi.variants() if integrators_run_on(v)))
    print(f"integrators: {', '.join(available_integrators()) or '(none yet)'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser, with the ``compare`` module's subcommands when it exists."""
    parser = argparse.ArgumentParser(
        prog="bsblc", description="Render Mitsuba 3 scenes with the bsblc_mi integrators.")
    parser.add_argument("--version", action="version", version=f"bsblc_mi {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="show tracebacks of errors (accepted anywhere on the line)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    render = sub.add_parser("render", help="render a scene progressively to an EXR file",
                            description="Render a Mitsuba XML scene in passes and write an EXR "
                            "whose header records the integrator, spp, time, seed and stats.")
    render.add_argument("scene", metavar="SCENE.xml", help="Mitsuba 3 scene file")
    render.add_argument("-o", "--output", required=True, metavar="OUT.exr", help="output EXR")
    render.add_argument("--integrator", metavar="NAME",
                        help="replace the scene's integrator by this plugin (lvc_bpt, bslc_bpt, "
                             "path, ptracer, ...)")
    budget = render.add_mutually_exclusive_group()
    budget.add_argument("--spp", type=_positive_int, metavar="N",
                        help="samples per pixel (default: the scene sampler's sample_count)")
    budget.add_argument("--time", type=_positive_float, metavar="SECONDS",
                        help="render passes until this many seconds have elapsed")
    render.add_argument("--spp-per-pass", type=_positive_int, default=1, metavar="K",
                        help="samples per pixel of each pass (default 1)")
    render.add_argument("--seed", type=_nonnegative_int, default=0, metavar="K",
                        help="seed of the first pass; pass i uses K+i (default 0)")
    render.add_argument("--sensor", type=_nonnegative_int, default=0, metavar="I",
                        help="sensor index (default 0)")
    render.add_argument("--variant", default=DEFAULT_VARIANT, metavar="V",
                        help=f"Mitsuba JIT variant (default {DEFAULT_VARIANT})")
    render.add_argument("-D", dest="define", action="append", metavar="KEY=VALUE",
                        help="scene default, as in Mitsuba's CLI (repeatable)")
    render.add_argument("--param", action="append", metavar="KEY=VALUE",
                        help="integrator property with --integrator; typed as bool/int/float/"
                             "string (repeatable)")
    render.add_argument("-q", "--quiet", action="store_true",
                        help="no progress output (errors and the summary only)")
    render.set_defaults(func=_cmd_render)

    info = sub.add_parser("info", help="show versions, libLLVM and available integrators")
    info.set_defaults(func=_cmd_info)

    if importlib.util.find_spec("bsblc_mi.compare") is not None:
        try:
            from . import compare
        except ImportError as e:  # an optional dependency of the comparison tools is missing
            print(f"bsblc: warning: the compare subcommands are unavailable: {e}",
                  file=sys.stderr)
        else:
            compare.register_cli(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of the ``bsblc`` console script.

    Returns:
        The exit status (0 on success).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = argv
    args.debug = debug
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        print("bsblc: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except CliError as e:
        if debug:
            traceback.print_exc()
        print(f"bsblc: error: {e}", file=sys.stderr)
        return e.code
    except Exception as e:  # anything else: still one line unless --debug
        if debug:
            traceback.print_exc()
        e = root_error(e)
        print(f"bsblc: error: {type(e).__name__}: {clean_error_message(e)} "
              "(run with --debug for the traceback)", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
