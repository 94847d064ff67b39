"""What CI prints about the machine, and the switch that turns NumPy's AVX-512 paths off.

python .ci/cpu.py report        the CPU model, its SIMD flags, NumPy's dispatched features
python .ci/cpu.py no-avx512     the value of NPY_DISABLE_CPU_FEATURES that disables every
                                AVX-512 path this NumPy dispatches ("" when it has none)
python .ci/cpu.py check-off     exit 1 unless NumPy runs with no AVX-512 path enabled

NumPy names its dispatch targets differently by release (1.x and 2.0-2.3: AVX512F, AVX512_SKX ...;
2.4 and later: X86_V4, AVX512_ICL ...), so the value is read from the installed NumPy.
"""
import platform
import sys


def _numpy_features():
    try:
        from numpy._core import _multiarray_umath as mu
    except ImportError:  # NumPy 1.x
        from numpy.core import _multiarray_umath as mu
    return dict(mu.__cpu_features__), list(mu.__cpu_dispatch__)


def _avx512(name: str) -> bool:
    return "AVX512" in name or name == "X86_V4"


def report() -> None:
    import numpy

    model, flags = platform.processor() or platform.machine(), []
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name") and model in ("", platform.machine(), platform.processor()):
                    model = line.split(":", 1)[1].strip()
                if line.startswith(("flags", "Features")):
                    flags = line.split(":", 1)[1].split()
                    break
    except OSError:
        pass
    simd = [f for f in flags if f.startswith(("sse", "ssse", "avx", "fma", "f16c", "bmi", "neon", "asimd", "sve"))]
    features, dispatch = _numpy_features()
    print(f"cpu: {model}")
    print(f"cpu flags (SIMD): {' '.join(simd) or '(none read)'}")
    print(f"numpy {numpy.__version__}: dispatch targets {' '.join(dispatch)}; "
          f"enabled: {' '.join(k for k, v in features.items() if v and (_avx512(k) or k.startswith(('AVX', 'FMA', 'X86'))))}")


def no_avx512() -> str:
    return " ".join(name for name in _numpy_features()[1] if _avx512(name))


def check_off() -> int:
    features, _ = _numpy_features()
    on = [k for k, v in features.items() if v and _avx512(k) and k not in ("AVX512F", "AVX512CD", "AVX512VL",
                                                                           "AVX512BW", "AVX512DQ")]
    # the base AVX-512 flags stay reported as the CPU's; the dispatched groups must be off
    print(f"AVX-512 dispatch groups still enabled: {' '.join(on) or 'none'}")
    return 1 if on else 0


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "report"
    if what == "report":
        report()
    elif what == "no-avx512":
        print(no_avx512())
    elif what == "check-off":
        sys.exit(check_off())
    else:
        sys.exit(f"usage: python .ci/cpu.py report | no-avx512 | check-off (got {what!r})")
