"""Where numba's compile time goes: run a `sitl` command and print every function it compiled.

`python tools/compile_profile.py [--depth N] -- demo --fast --monitor-port 0` runs the command in
this process with a listener on numba's "numba:compile" events (fired only on a cache miss; a
function loaded from the cache costs no event) and prints, when it ends, the compiles as a tree:
inclusive seconds of the compiling thread's CPU (the function and the callees it compiled; wall
seconds beside, which on a busy machine are several times more), the exclusive part, and numba's own
split of each function into its compiler lock (type inference, lowering) and LLVM (optimisation,
machine code). Run it on a cold cache (XDG_CACHE_HOME=$(mktemp -d)) to see a first run.
"""
from __future__ import annotations

import argparse
import sys
import time

import sitl  # noqa: F401  (first: it sets NUMBA_CACHE_DIR, which numba reads once, when it is imported)
from numba.core import event


class _Tree(event.Listener):
    def __init__(self):
        self.stack: list[dict] = []
        self.roots: list[dict] = []

    def on_start(self, ev):
        d = ev.data["dispatcher"]
        node = {"name": f"{d.py_func.__module__}.{d.py_func.__qualname__}", "t0": time.perf_counter(),
                "cpu0": time.thread_time(),
                "children": [], "dispatcher": d, "args": ev.data["args"]}
        (self.stack[-1]["children"] if self.stack else self.roots).append(node)
        self.stack.append(node)

    def on_end(self, ev):
        node = self.stack.pop()
        node["s"] = time.perf_counter() - node["t0"]
        node["cpu"] = time.thread_time() - node["cpu0"]


def _timers(node) -> str:
    for cres in node["dispatcher"].overloads.values():
        timers = (cres.metadata or {}).get("timers", {})
        if timers:
            return f"  (compiler {timers.get('compiler_lock', 0):.2f} s, llvm {timers.get('llvm_lock', 0):.2f} s)"
    return ""


def report(roots, depth: int, out=sys.stdout) -> None:
    def walk(node, level):
        own = node["cpu"] - sum(c["cpu"] for c in node["children"])
        print(f"{'  ' * level}{node['cpu']:7.2f} s cpu ({node['s']:6.1f} s wall)  own {own:6.2f} s  {node['name']}"
              f"{_timers(node)}", file=out)
        if level + 1 < depth:
            for c in sorted(node["children"], key=lambda c: -c["s"]):
                walk(c, level + 1)
    for r in roots:
        walk(r, 0)
    print(f"{sum(r['cpu'] for r in roots):7.2f} s cpu ({sum(r['s'] for r in roots):.1f} s wall) total compile, "
          f"{len(roots)} top-level functions", file=out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--depth", type=int, default=3, help="levels of the call tree to print (default 3)")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="the sitl command line, after --")
    args = ap.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    tree = _Tree()
    event.register("numba:compile", tree)
    from sitl.cli import main as sitl_main
    t0 = time.perf_counter()
    try:
        rc = sitl_main(command)
    finally:
        print(f"--- {time.perf_counter() - t0:.1f} s wall; numba compiles (inclusive, exclusive):")
        report(tree.roots, args.depth)
    return rc


if __name__ == "__main__":
    sys.exit(main())
