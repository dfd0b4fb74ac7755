"""Run the ``vcan``-marked tests inside a QEMU VM whose Debian kernel has SocketCAN.

The VM is booted with virtme-ng (``vng``), which shares the host's file system with the guest,
so the guest runs this checkout with the host's Python and virtualenv. The guest's ``/tmp``
(and ``/run``) are its own tmpfs: every host directory the guest must see there (the results
directory, a checkout under ``/tmp``) is shared explicitly with ``--rwdir``. ``vng`` echoes the
guest console with escape codes, so results are read from files, never from its stdout.

virtme-ng's root mount is uncached 9p, on which every Python import costs many emulated round
trips; the guest script (``guest.sh`` in the results directory) therefore mounts a second,
read-only, page-cached export of the host root and runs pytest chrooted into it, with the
checkout, the results directory and ``/tmp`` bound in live and writable (falling back to the
plain root if that mount fails; ``root-mode`` records which was used).

Run by hand (prints the inner pytest's summary, exit status as pytest's)::

    .venv/bin/python tests/vm/launcher.py [extra pytest args]

Any other command of the checkout runs in the same guest with :func:`run_command_in_vm`
(``benchmarks/bench_vm_realtime.py`` boots it once for all its rows).
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
#: Generous bound for boot + the inner run under TCG emulation (20-30x slower Python) [s].
VM_TIMEOUT_S = 15 * 60.0
#: Guest memory; numpy/fmpy imports plus a few child processes fit comfortably.
VM_MEMORY = "2G"
#: Guest paths that are a fresh tmpfs inside virtme-ng (host content there is invisible).
GUEST_PRIVATE = ("/tmp", "/run", "/var/tmp", "/dev")
INSTALL_HINT = "sudo apt-get install qemu-system-x86 linux-image-amd64 busybox-static"
GUEST_SETUP = "modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0"


class VmUnavailable(RuntimeError):
    """The VM cannot be started here (no qemu, no kernel image, no vng, no busybox)."""


@dataclass
class InnerResult:
    """What the pytest inside the guest reported."""

    exit_status: int | None            # None: the guest never got to write it
    outcomes: dict[str, str] = field(default_factory=dict)  # node id -> passed/failed/...
    durations: dict[str, float] = field(default_factory=dict)  # node id -> guest time [s]
    log: str = ""                      # the inner pytest's stdout + stderr
    boot_s: float = float("nan")       # host start -> guest shell running [s]
    inner_s: float = float("nan")      # inner pytest wall time [s]
    total_s: float = float("nan")      # whole vng run [s]
    root_mode: str = "?"               # "cached" (fast chroot view) or "uncached" (fallback)

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for outcome in self.outcomes.values():
            out[outcome] = out.get(outcome, 0) + 1
        return out

    def summary(self) -> str:
        lines = [f"{outcome:8s} {self.durations.get(node, float('nan')):6.1f} s  {node}"
                 for node, outcome in sorted(self.outcomes.items())]
        lines.append(f"inner pytest exit {self.exit_status}, {self.counts()}; boot {self.boot_s:.1f} s, "
                     f"inner run {self.inner_s:.1f} s, whole VM {self.total_s:.1f} s, "
                     f"{self.root_mode} root")
        return "\n".join(lines)


def find_kernel(boot: Path = Path("/boot")) -> Path:
    """The newest Debian amd64 kernel image that has the vcan module installed."""
    def version_key(path: Path) -> list[int]:
        return [int(n) for n in re.findall(r"\d+", path.name)]

    for image in sorted(boot.glob("vmlinuz-*-amd64"), key=version_key, reverse=True):
        release = image.name.removeprefix("vmlinuz-")
        if list(Path("/lib/modules", release).rglob("vcan.ko*")):
            return image
    raise VmUnavailable(f"no /boot/vmlinuz-*-amd64 with vcan.ko in /lib/modules ({INSTALL_HINT})")


def _tool_path() -> str:
    """PATH with this interpreter's bin first: vng runs its helpers (virtme-run) from PATH."""
    return os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])


def check_available() -> Path:
    """Return the kernel image to boot, or raise VmUnavailable saying what is missing."""
    path = _tool_path()
    for tool, what in (("vng", "pip install virtme-ng (the project's [vm] extra)"),
                       ("qemu-system-x86_64", INSTALL_HINT), ("busybox", INSTALL_HINT)):
        if shutil.which(tool, path=path) is None:
            raise VmUnavailable(f"{tool} not found: {what}")
    return find_kernel()


def vcan_test_files(tests_dir: Path = REPO / "tests") -> list[Path]:
    """Test modules that mention the vcan marker: the inner run collects only these.

    Collecting the whole suite under TCG would import every module at a 20-30x slowdown; a
    file that merely mentions vcan costs only its own import, since ``-m vcan`` deselects.
    """
    return sorted(p for p in tests_dir.rglob("test_*.py")
                  if p.name != "test_vcan_in_vm.py" and "vcan" in p.read_text(encoding="utf-8"))


def _shared_dirs(*paths: Path) -> list[str]:
    """--rwdir options for the paths that would otherwise be hidden by a guest tmpfs."""
    opts = []
    for path in paths:
        text = str(path.resolve())
        if any(text == p or text.startswith(p + "/") for p in GUEST_PRIVATE):
            opts.append(f"--rwdir={text}")
    return opts


#: 9p tag of a second, read-only export of the host root that the guest mounts with page
#: caching (virtme-ng mounts its root uncached: every import then costs several 9p round trips
#: under TCG, and Python imports in the guest got 3-5x faster with the cached view).
CACHED_ROOT_TAG = "smc_hostroot"
QEMU_CACHED_ROOT = (f"-virtfs local,path=/,mount_tag={CACHED_ROOT_TAG},security_model=none,"
                    "readonly=on,multidevs=remap")
_GUEST_SH = """\
OUT={out}; REPO={repo}; VENV={venv}
date +%s.%N > "$OUT/booted"
if ! ({setup}) > "$OUT/setup.log" 2>&1; then
    cp "$OUT/setup.log" "$OUT/inner.log"; echo 97 > "$OUT/inner.rc"; exit 0
fi
# The cached read-only view of the host becomes the root; the checkout, the results dir and
# /tmp stay live (uncached, writable) inside it; the virtualenv is read through the cache.
ROOT=/
if mkdir -p /mnt/h && mount -t 9p -o trans=virtio,version=9p2000.L,access=any,msize=524288,cache=loose,ro {tag} /mnt/h; then
    ROOT=/mnt/h
    if [ -d "/mnt/h$VENV" ]; then mkdir -p /mnt/venv && mount --bind "/mnt/h$VENV" /mnt/venv; fi
    mount -t tmpfs tmp /mnt/h/tmp
    for d in proc sys dev run; do mount --rbind "/$d" "/mnt/h/$d"; done
    for p in "$REPO" "$OUT"; do mkdir -p "/mnt/h$p" && mount --bind "$p" "/mnt/h$p"; done
    if [ -d /mnt/venv ]; then mount --bind /mnt/venv "/mnt/h$VENV"; fi
    echo cached > "$OUT/root-mode"
else
    echo uncached > "$OUT/root-mode"
fi
chroot "$ROOT" sh -c {inner} > "$OUT/inner.log" 2>&1
echo $? > "$OUT/inner.rc"
date +%s.%N > "$OUT/done"
"""


def guest_script(out_dir: Path, files: list[Path], pytest_args: list[str]) -> str:
    """The shell script run as root in the guest: create vcan0, run pytest, record results."""
    pytest_cmd = [guest_python(), "-m", "pytest", "-m", "vcan", "-p", "no:cacheprovider",
                  f"--junitxml={out_dir / 'vcan.xml'}", "-v", *map(str, files), *pytest_args]
    return command_script(out_dir, pytest_cmd)


def guest_python() -> str:
    """The interpreter the guest runs: the checkout's virtualenv (this one if it has none)."""
    python = REPO / ".venv" / "bin/python"
    return str(python) if python.exists() else sys.executable


def command_script(out_dir: Path, argv: list[str]) -> str:
    """The shell script run as root in the guest: create vcan0, run ``argv`` in the checkout
    (``SMC_HIL_IN_VM=1`` set), record its exit status in ``inner.rc`` and its output in
    ``inner.log``."""
    q = shlex.quote
    inner = (f"cd {q(str(REPO))} && exec env SMC_HIL_IN_VM=1 PYTHONUNBUFFERED=1 "
             f"PYTHONDONTWRITEBYTECODE=1 {' '.join(map(q, argv))}")
    return _GUEST_SH.format(out=q(str(out_dir)), repo=q(str(REPO)), venv=q(str(REPO / ".venv")),
                            setup=GUEST_SETUP, tag=CACHED_ROOT_TAG, inner=q(inner))


def run_in_vm(out_dir: Path, pytest_args: list[str] | None = None,
              timeout_s: float = VM_TIMEOUT_S) -> InnerResult:
    """Boot the VM, run the vcan tests inside, and return what the inner pytest reported.

    Raises VmUnavailable if the VM cannot be started and TimeoutError (after killing the VM)
    if it does not finish within ``timeout_s``.
    """
    out_dir = out_dir.resolve()
    return boot(out_dir, guest_script(out_dir, vcan_test_files(), pytest_args or []), timeout_s)


def run_command_in_vm(out_dir: Path, argv: list[str], timeout_s: float = VM_TIMEOUT_S) -> InnerResult:
    """Boot the VM once and run ``argv`` (a command of this checkout, e.g. a benchmark) inside,
    with vcan0 up; ``argv`` writes its results under ``out_dir`` (shared with the guest).

    Raises as :func:`run_in_vm`.
    """
    out_dir = out_dir.resolve()
    return boot(out_dir, command_script(out_dir, argv), timeout_s)


#: The checkout's packages compiled to bytecode on the host before a boot.
CHECKOUT_PACKAGES = ("bridge", "controller", "smc_hil", "benchmarks", "tests")


def compile_checkout() -> None:
    """Write the checkout's ``__pycache__`` on the host (seconds here): the guest never writes
    bytecode, and where the host does not either (``PYTHONDONTWRITEBYTECODE``) every guest
    process compiled the project's modules from source under TCG -- minutes of start-up per
    process, enough for hil's 300 s wait for its controller to expire under load."""
    subprocess.run([guest_python(), "-m", "compileall", "-q", "-j", "0",
                    *[str(REPO / p) for p in CHECKOUT_PACKAGES if (REPO / p).is_dir()]],
                   cwd=REPO, stdout=subprocess.DEVNULL, check=False)


def boot(out_dir: Path, script_text: str, timeout_s: float) -> InnerResult:
    """Write ``script_text`` as ``out_dir/guest.sh``, boot the VM running it as root, wait up
    to ``timeout_s`` [s] and read what it recorded."""
    kernel = check_available()
    compile_checkout()
    out_dir = out_dir.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    script = out_dir / "guest.sh"
    script.write_text(script_text)
    cmd = ["vng", "--disable-kvm", "--rw", "--memory", VM_MEMORY, "--user", "root",
           *_shared_dirs(out_dir, REPO), f"--qemu-opts={QEMU_CACHED_ROOT}",
           "--run", str(kernel), "--exec", f"sh {shlex.quote(str(script))}"]
    env = dict(os.environ, PATH=_tool_path())
    start = time.time()
    with open(out_dir / "console.log", "wb") as console:
        # Own session: on timeout the whole tree (vng, qemu) is killed by its group id.
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                                stdout=console, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise TimeoutError(f"VM did not finish within {timeout_s:.0f} s; "
                               f"console in {out_dir / 'console.log'}") from None
    return _read_results(out_dir, start, time.time())


def _read_float(path: Path) -> float | None:
    try:
        return float(path.read_text().strip())
    except (OSError, ValueError):
        return None


def _read_results(out_dir: Path, start: float, end: float) -> InnerResult:
    rc = _read_float(out_dir / "inner.rc")
    log_path = out_dir / "inner.log"
    result = InnerResult(exit_status=None if rc is None else int(rc),
                         log=log_path.read_text(errors="replace") if log_path.exists() else "",
                         total_s=end - start)
    if (out_dir / "root-mode").exists():
        result.root_mode = (out_dir / "root-mode").read_text().strip()
    booted, done = _read_float(out_dir / "booted"), _read_float(out_dir / "done")
    if booted is not None:
        result.boot_s = booted - start
        if done is not None:
            result.inner_s = done - booted
    if (out_dir / "vcan.xml").exists():
        result.outcomes, result.durations = parse_junit(out_dir / "vcan.xml")
    return result


def parse_junit(path: Path) -> tuple[dict[str, str], dict[str, float]]:
    """From a pytest junit XML file: ``classname::test`` -> outcome (passed/failed/error/
    skipped) and -> duration [s]."""
    outcomes: dict[str, str] = {}
    durations: dict[str, float] = {}
    for case in ET.parse(path).getroot().iter("testcase"):
        node = f"{case.get('classname')}::{case.get('name')}"
        kinds = {child.tag for child in case}
        outcome = next((k for k in ("failure", "error", "skipped") if k in kinds), "passed")
        outcomes[node] = {"failure": "failed"}.get(outcome, outcome)
        durations[node] = float(case.get("time", "nan"))
    return outcomes, durations


def main(argv: list[str]) -> int:
    out_dir = REPO / "build" / "vm-vcan"
    result = run_in_vm(out_dir, argv)
    print(result.log)
    print(result.summary())
    return 1 if result.exit_status is None else result.exit_status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
