"""A run compiles only what it needs (issue 10: the first `sitl demo` sat silent for 80 s of
compilation), and says what it compiles while it does."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from numba import njit

from sitl import kernel, propulsion
from sitl.compile_notice import CompileNotices
from numba.core import event

ROOT = Path(__file__).resolve().parent.parent


def test_a_plant_compiles_only_its_own_fidelity_level():
    """A first_order quad's warm-up loads or compiles its own step, none of the electrical levels:
    in a fresh process (numba's cache, warm or cold, fills a dispatcher's signatures only for what
    is compiled or loaded)."""
    probe = ("from sitl.airframe import load_airframe, resolve_airframe_path; from sitl.plant import Plant;"
             "from sitl import kernel, propulsion;"
             "Plant(load_airframe(resolve_airframe_path('quad_x'))).warm_up();"
             "fs = [kernel.step_first_order, kernel.step_switching, kernel.step_averaged, kernel.step_mechanical,"
             "      propulsion.advance_switching, propulsion.advance_averaged, propulsion.advance_propulsion];"
             "print([f.__name__ for f in fs if f.signatures])")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['step_first_order']"


def test_each_level_has_its_step_kernel():
    assert [f.__name__ for f in kernel.PLANT_STEPS] == [
        f"step_{name}" for name, _ in sorted(propulsion.LEVELS.items(), key=lambda item: item[1])]


def test_compile_notices_name_each_top_level_compile_once_with_its_duration():
    """Only a cache miss compiles; a callee compiled inside its caller is not announced apart."""
    lines: list[str] = []
    listener = CompileNotices(lines.append)
    event.register("numba:compile", listener)
    try:
        @njit
        def inner(x):
            return x * 2.0

        @njit
        def outer(x):
            return inner(x) + 1.0

        assert outer(1.0) == 3.0
        assert outer(2.0) == 5.0       # already compiled: no event
    finally:
        event.unregister("numba:compile", listener)
    assert len(lines) == 3, lines
    assert "cached in" in lines[0]
    assert lines[1].strip().startswith("compiling") and lines[1].rstrip().endswith("outer ...")
    assert lines[2].strip().startswith("compiled") and "outer in" in lines[2] and lines[2].endswith(" s")


def _holds_array(t) -> bool:
    from numba.core import types
    if isinstance(t, types.Array):
        return True
    return isinstance(t, types.BaseTuple) and any(_holds_array(e) for e in t.types)


def test_functions_compiled_without_reference_counting_return_no_arrays():
    """A function compiled with _nrt=False (kernel.py's docstring) that returned an array would have
    its caller release a reference it never took (numba checks only that a returned array was an
    argument): every overload compiled or loaded after a step at each level."""
    import importlib

    import numpy as np
    from numba.core.registry import CPUDispatcher

    from sitl.airframe import load_airframe, resolve_airframe_path
    from sitl.plant import Plant
    from sitl.types import ActuatorCommands

    airframe = load_airframe(resolve_airframe_path("tricopter"))
    for level in propulsion.LEVELS:
        plant = Plant(airframe, level)
        plant.step(ActuatorCommands(np.full(3, 0.5), np.zeros(1), np.full(3, 400.0)), 4000)
    checked = []
    for name in ("kernel", "frame", "rigid_body", "ground", "rotations", "atmosphere", "propeller", "servo",
                 "battery", "bldc_motor", "esc", "inverter", "propulsion"):
        module = importlib.import_module(f"sitl.{name}")
        for attr, f in vars(module).items():
            if isinstance(f, CPUDispatcher) and f.py_func.__module__ == module.__name__ \
                    and f.targetoptions.get("_nrt") is False:
                for cres in f.overloads.values():
                    assert not _holds_array(cres.signature.return_type), (attr, cres.signature)
                    checked.append(attr)
    assert {"derivatives", "update_load_coef", *(f.__name__ for f in kernel.PLANT_STEPS)} <= set(checked)
