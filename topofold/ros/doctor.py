"""``topofold doctor``: is this machine ready to run TopoFold, and if not, what to do.

Each check runs on its own and says ok, warn (runs, but not as TopoFold measured it) or FAIL
(something will not run), with what it found and, where it is not ok, what to do:

- Python and the installed dependencies against the pins TopoFold was installed with;
- rclpy with its RMW, and two processes finding each other over DDS on this machine's
  ``ROS_DOMAIN_ID`` (the time it took);
- OpenBLAS's kernels (the sim's numbers depend on them: ``topofold/repro.py``);
- torch (a CPU build, its threads), pybullet's deformable world, pinocchio with the Panda
  URDF the sim loads, numba's compiler and its cache;
- the committed weights, loaded as the nodes load them (``torch.load(weights_only=True)``);
- free disk for run folders;
- with ``--calibration FILE``: a real camera's calibration YAML (``topofold calibrate``): its
  table pose, what the bridge will publish with it; with ``--camera SOURCE`` too: a frame
  from the camera (a device at the calibrated size) within a few seconds, of that size;
- with ``--robot-base FILE``: where the arm stands (``topofold calibrate robot``): it loads,
  and the touches it was fitted from agreed (residual rms, tilt).

Exit 1 when any check FAILs. ``--json`` prints the same as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

OK, WARN, FAIL = "ok", "warn", "FAIL"
MIN_FREE_GB = 2.0
DDS_TIMEOUT_S = 15.0


@dataclass(frozen=True)
class Check:
    name: str
    status: str  # OK, WARN or FAIL
    detail: str
    fix: str = ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="one JSON object")
    parser.add_argument("--skip", nargs="+", default=[], metavar="CHECK",
                        help=f"leave out these checks ({', '.join(CHECKS)})")
    parser.add_argument("--calibration", type=Path, default=None,
                        help="also check a real camera's calibration YAML (topofold calibrate)")
    parser.add_argument("--robot-base", type=Path, default=None, metavar="FILE",
                        help="also check a robot_base YAML (topofold calibrate robot); with "
                             "--calibration, also that the camera, the workspace and the arm "
                             "fit together (cell)")
    parser.add_argument("--home-q", default=None, metavar="Q1,...,Q7",
                        help="with --calibration and --robot-base: the controller's home_q to "
                             "check out of view (default the bench's)")
    parser.add_argument("--workspace-lo", default=None, metavar="X,Y,Z",
                        help="with --calibration and --robot-base: the controller's "
                             "workspace_lo (m, table frame; default the bench's)")
    parser.add_argument("--workspace-hi", default=None, metavar="X,Y,Z",
                        help="with --calibration and --robot-base: the controller's "
                             "workspace_hi")
    parser.add_argument("--camera", default=None, metavar="SOURCE",
                        help="also read a frame from this camera: /dev/videoN, a video or an "
                             "image folder (with --calibration: at its size)")


def pin_problems(requirements: list[str], installed: Callable[[str], str | None]
                 ) -> list[str]:
    """One line per requirement (``name==1.2`` / ``name>=1,<2``, markers ignored unless an
    extra) that the installed version (``installed(name)``, None: missing) does not meet."""
    from packaging.requirements import Requirement

    lines = []
    for text in requirements:
        req = Requirement(text)
        if req.marker is not None and "extra" in str(req.marker):
            continue
        have = installed(req.name)
        if have is None:
            lines.append(f"{req.name} is not installed (wanted {req.specifier})")
        elif req.specifier and not req.specifier.contains(have, prereleases=True):
            lines.append(f"{req.name} {have} is installed, {req.specifier} wanted")
    return lines


def _installed(name: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return None


def check_python() -> Check:
    v = sys.version_info
    if v < (3, 11):
        return Check("python", FAIL, f"Python {v.major}.{v.minor}",
                     "TopoFold needs Python 3.11 or newer (TOPOFOLD_PYTHON=/path/to/python3.11)")
    return Check("python", OK, f"Python {sys.version.split()[0]} at {sys.executable}")


def check_dependencies() -> Check:
    from importlib.metadata import PackageNotFoundError, requires

    try:
        reqs = requires("topofold") or []
    except PackageNotFoundError:
        return Check("dependencies", FAIL, "the topofold package is not installed",
                     "run ./run once (it creates .venv and installs everything)")
    problems = pin_problems(reqs, _installed)
    base = [r for r in reqs if "extra" not in r.partition(";")[2]]
    if problems:
        return Check("dependencies", FAIL, "; ".join(problems),
                     "reinstall: ./run reinstalls when pyproject.toml changed, or "
                     ".venv/bin/pip install -e '.[dev]'")
    return Check("dependencies", OK, f"{len(base)} requirements met, torch {_installed('torch')}"
                 f", numpy {_installed('numpy')}, pybullet {_installed('pybullet')}")


def check_ros() -> Check:
    try:
        import rclpy  # noqa: F401
        from rclpy.utilities import get_rmw_implementation_identifier
    except ImportError as err:
        return Check("ros", FAIL, f"rclpy does not import: {err}",
                     "install ros-jazzy-rclpy with an RMW (ros-jazzy-rmw-fastrtps-cpp), as "
                     "pyproject.toml does")
    rmw = get_rmw_implementation_identifier()
    domain = os.environ.get("ROS_DOMAIN_ID", "0 (unset)")
    scope = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET (unset)")
    detail = f"rclpy with {rmw}; ROS_DOMAIN_ID {domain}, discovery range {scope}"
    if not scope.startswith("LOCALHOST"):
        return Check("ros", WARN, detail, "set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST to keep "
                     "the node graph on this machine (./run does)")
    return Check("ros", OK, detail)


_TALKER = textwrap.dedent("""
    import sys, time, rclpy
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node("_topofold_doctor_talker")
    pub = node.create_publisher(String, sys.argv[1], 10)
    end = time.monotonic() + float(sys.argv[2])
    while rclpy.ok() and time.monotonic() < end:
        pub.publish(String(data="ping"))
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()
""")


def check_dds(timeout_s: float = DDS_TIMEOUT_S) -> Check:
    """A child process publishes; this one must hear it within ``timeout_s``."""
    import rclpy
    from std_msgs.msg import String

    topic = f"/topofold_doctor_{os.getpid()}"
    child = subprocess.Popen([sys.executable, "-c", _TALKER, topic, str(timeout_s + 2)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    from rclpy.executors import SingleThreadedExecutor

    heard: list[float] = []
    start = time.monotonic()
    context = rclpy.Context()  # its own: the process may have another one running
    try:
        rclpy.init(context=context)
        node = rclpy.create_node("_topofold_doctor", context=context,
                                 start_parameter_services=False)
        node.create_subscription(String, topic, lambda _m: heard.append(time.monotonic()), 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        while not heard and time.monotonic() - start < timeout_s and child.poll() is None:
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        died = child.poll()  # before it was told to stop: the publisher itself failed
        child.terminate()
        try:
            _, err = child.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            child.kill()
            _, err = child.communicate()
    if heard:
        return Check("dds", OK, f"a second process heard in {heard[0] - start:.1f} s (its "
                                "start, discovery and the first message)")
    if died is not None and died != 0:
        return Check("dds", FAIL, f"the test publisher failed: {(err or '').strip()[-300:]}",
                     "see the error; rclpy must import in a fresh process")
    return Check("dds", FAIL, f"nothing heard from a second process in {timeout_s:g} s",
                 "processes on this machine do not find each other: check that "
                 "ROS_DOMAIN_ID is the same for both and ROS_AUTOMATIC_DISCOVERY_RANGE="
                 "LOCALHOST, that loopback multicast / shared memory is not blocked "
                 "(containers: --ipc=host or FASTDDS_BUILTIN_TRANSPORTS=UDPv4)")


def check_blas() -> Check:
    from topofold.repro import blas_report

    rep = blas_report()
    detail = (f"OpenBLAS {rep['openblas_version']} runs its {rep['openblas_core']} kernels "
              f"(wanted: {rep['wanted_core'] or 'any, this CPU has no pinned kernels'})")
    if rep["warning"]:
        return Check("blas", WARN, detail, rep["warning"])
    return Check("blas", OK, detail)


def check_torch() -> Check:
    import torch

    detail = f"torch {torch.__version__}, {torch.get_num_threads()} threads"
    if torch.cuda.is_available():
        return Check("torch", OK, detail + f", CUDA {torch.version.cuda} (TopoFold runs on "
                     "the CPU; its figures are CPU figures)")
    t = torch.ones(64, 64)
    if float((t @ t).sum()) != 64.0 ** 3:
        return Check("torch", FAIL, detail + ": a matrix product came out wrong",
                     "reinstall torch==2.13.0")
    return Check("torch", OK, detail + ", CPU build")


def check_pybullet() -> Check:
    import pybullet as p

    cid = p.connect(p.DIRECT)
    try:
        p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
        p.setGravity(0, 0, -9.8, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
    finally:
        p.disconnect(cid)
    return Check("pybullet", OK, "a deformable world steps (headless, DIRECT)")


def check_pinocchio() -> Check:
    import pinocchio as pin

    from topofold_sim import panda

    urdf = panda.urdf_path()
    if not urdf.is_file():
        return Check("pinocchio", FAIL, f"no Panda URDF at {urdf}",
                     "reinstall pybullet (it ships pybullet_data with the URDF)")
    model = pin.buildModelFromUrdf(str(urdf))
    return Check("pinocchio", OK, f"pinocchio {pin.__version__}: the Panda ({model.nq} joints) "
                 f"from {urdf.name}")


def check_numba() -> Check:
    import numba

    @numba.njit(cache=False)
    def twice(x):
        return 2.0 * x

    if twice(2.0) != 4.0:
        return Check("numba", FAIL, "a compiled function came out wrong", "reinstall numba")
    import topofold_dynamics

    cache = os.environ.get("NUMBA_CACHE_DIR", "")
    # numba caches the compiled dynamics pass beside its source unless told otherwise
    where = Path(cache) if cache else Path(topofold_dynamics.__file__).resolve().parent
    writable = os.access(where, os.W_OK)
    detail = f"numba {numba.__version__} compiles; its cache in {where}"
    if not writable:
        return Check("numba", WARN, detail + " is not writable",
                     "set NUMBA_CACHE_DIR to a writable folder, or every process compiles the "
                     "dynamics pass again (seconds at start)")
    return Check("numba", OK, detail)


def check_weights() -> Check:
    from topofold_dynamics.train import load_models
    from topofold_perception.infer import Perceiver

    perceiver = Perceiver.load()
    load_models()
    n = sum(p.numel() for p in perceiver.model.parameters())
    return Check("weights", OK, f"the committed perception network ({n} parameters), "
                 "f_forward and f_feedback load with weights_only=True")


def check_disk() -> Check:
    free = shutil.disk_usage(Path.cwd()).free / 1e9
    detail = f"{free:.1f} GB free in {Path.cwd()}"
    if free < MIN_FREE_GB:
        return Check("disk", WARN, detail, f"a fold run's folder takes ~10 MB and a dataset "
                     f"up to a few hundred MB: free at least {MIN_FREE_GB:g} GB")
    return Check("disk", OK, detail)


CAMERA_TIMEOUT_S = 5.0  # a webcam's first frame can take a second or two


def check_calibration(path: Path) -> Check:
    """The calibration loads, has a table pose with the camera above the table, and its
    overhead view (if any) lies within the camera's image."""
    from topofold_perception.bridge import BridgeError, load_calibration
    from topofold_perception.calibrate import CalibrationError, Rectifier, describe_calibration

    try:
        calibration = load_calibration(path)
        lines = describe_calibration(calibration)
    except (BridgeError, CalibrationError) as err:
        return Check("calibration", FAIL, str(err), "make one with topofold calibrate camera "
                                                    "and topofold calibrate table")
    detail = "; ".join(line.strip() for line in lines)
    if calibration.R_cam_table is None:
        return Check("calibration", FAIL, detail, f"topofold calibrate table IMAGE "
                                                  f"--calibration {path} --out {path}")
    if calibration.overhead is not None and Rectifier(calibration).outside > 0.05:
        return Check("calibration", WARN, detail, "the overhead view sees past the camera's "
                                                  "image (black there): move its centre "
                                                  "(calibrate table --overhead-centre) or "
                                                  "the camera")
    return Check("calibration", OK, detail)


ROBOT_RMS_WARN_MM = 3.0  # calibrate robot's residual bound (base_calibration.RESIDUAL_WARN_MM)


def check_robot_base(path: Path) -> Check:
    """The robot_base loads; the fit it came from (if recorded) agreed with its touches."""
    import math

    import numpy as np

    from topofold_sim import panda
    from topofold_sim.errors import SimError

    try:
        base, entry = panda.load_base_entry(path)
    except SimError as err:
        return Check("robot_base", FAIL, str(err), "make one with topofold calibrate touch "
                                                   "and topofold calibrate robot")
    fit = entry.get("fit") if isinstance(entry.get("fit"), dict) else {}
    shift = float(np.linalg.norm(base.translation - panda.BasePose().translation)) * 1e3
    detail = f"{base.describe()}, {shift:.0f} mm from the bench's base"
    if not fit:
        return Check("robot_base", WARN, detail + "; no fit recorded",
                     "fit it from touches: topofold calibrate robot TOUCHES --out FILE")
    detail += (f"; fitted ({fit.get('dof')}-DoF) from {fit.get('touches')} touches, residual "
               f"rms {float(fit.get('rms_mm', math.nan)):.2f} mm, tilt "
               f"{float(fit.get('tilt_deg', math.nan)):.2f} deg")
    if not float(fit.get("rms_mm", math.inf)) <= ROBOT_RMS_WARN_MM:
        return Check("robot_base", WARN, detail, "the touches disagree: touch again (calibrate "
                                                 "robot names the worst) and refit")
    return Check("robot_base", OK, detail)


CELL_REACH_WARN = 0.5  # of the seen workspace, the least share the arm should reach


def check_cell(calibration_path: Path, base_path: Path, home_q: tuple[float, ...] | None = None,
               workspace=None) -> Check:
    """The camera, the workspace box and the arm fit together (``cell_layout``): the camera
    sees the workspace's table, the arm reaches most of what is seen, and at home the arm is
    out of the image."""
    from topofold_control.cell_layout import cell_layout
    from topofold_perception.bridge import BridgeError, load_calibration
    from topofold_sim import panda
    from topofold_sim.errors import SimError

    try:
        calibration = load_calibration(calibration_path)
        base = panda.load_base_pose(base_path)
    except (BridgeError, SimError) as err:
        return Check("cell", FAIL, str(err), "fix the calibration and robot_base checks first")
    if calibration.R_cam_table is None:
        return Check("cell", FAIL, "the calibration has no table pose",
                     f"topofold calibrate table IMAGE --calibration {calibration_path}")
    layout = cell_layout(calibration.camera_model(), base, workspace=workspace,
                         home_q=home_q if home_q is not None else panda.HOME_Q_RAD)
    detail = layout.describe()
    if layout.seen_area_m2 <= 0:
        return Check("cell", FAIL, detail, "the camera sees none of the workspace: do the "
                                           "calibration and the robot base share the table "
                                           "frame (the same board origin)?")
    if layout.home_in_view:
        return Check("cell", WARN, detail, "at home the arm hides part of the image: give the "
                                           "controller a home out of view (-p "
                                           "'controller.home_q:=[...]')")
    if layout.reachable_share < CELL_REACH_WARN:
        return Check("cell", WARN, detail, "the arm reaches little of what the camera sees: "
                                           "move the garment area, the arm or the camera")
    return Check("cell", OK, detail)


def check_camera(source: str, calibration_path: Path | None,
                 timeout_s: float = CAMERA_TIMEOUT_S) -> Check:
    """A frame from ``source`` within ``timeout_s``, of the calibration's size if given."""
    from topofold_perception.bridge import BridgeError, FrameSource, LiveFrames, load_calibration

    size = None
    if calibration_path is not None:
        try:
            calibration = load_calibration(calibration_path)
            size = (calibration.width, calibration.height)
        except BridgeError as err:
            return Check("camera", FAIL, f"no size to ask for: {err}", "fix the calibration")
    try:
        frames = FrameSource.open(source, device_size=size)
    except BridgeError as err:
        return Check("camera", FAIL, str(err), "check the device (v4l2-ctl --list-devices), "
                                               "its permissions (the video group) and that "
                                               "nothing else holds it")
    start = time.monotonic()
    live = LiveFrames(frames)
    try:
        while (got := live.latest()) is None and not live.ended \
                and time.monotonic() - start < timeout_s:
            time.sleep(0.02)
    finally:
        live.close()
        frames.close()
    if got is None:
        return Check("camera", FAIL, f"no frame from {frames.description} in "
                                     f"{time.monotonic() - start:.1f} s"
                                     + (f" ({live.reason})" if live.reason else ""),
                     "check the device's cable and that it streams (e.g. with "
                     "ffplay or cheese)")
    h, w = got[0].shape[:2]
    detail = f"a {w}x{h} frame from {frames.description} in {time.monotonic() - start:.1f} s"
    if size is not None and (w, h) != size:
        return Check("camera", FAIL, detail + f", not the calibrated {size[0]}x{size[1]}",
                     "calibrate at this size, or give the source at the calibrated one")
    return Check("camera", OK, detail)


CHECKS: dict[str, Callable[[], Check]] = {
    "python": check_python, "dependencies": check_dependencies, "ros": check_ros,
    "dds": check_dds, "blas": check_blas, "torch": check_torch, "pybullet": check_pybullet,
    "pinocchio": check_pinocchio, "numba": check_numba, "weights": check_weights,
    "disk": check_disk,
}


def run_checks(names: list[str], extra: dict[str, Callable[[], Check]] | None = None
               ) -> list[Check]:
    """Each named check, then the ``extra`` ones; one that raises is a FAIL naming the
    error."""
    out = []
    checks = {**{name: CHECKS[name] for name in names}, **(extra or {})}
    for name, check in checks.items():
        try:
            out.append(check())
        except Exception as err:  # a check must report, never stop the others
            out.append(Check(name, FAIL, f"{type(err).__name__}: {err}",
                             "see the error; ./run reinstalls the environment"))
    return out


def _home_q(args: argparse.Namespace) -> tuple[float, ...] | None:
    from topofold_sim import panda

    text = getattr(args, "home_q", None)
    return None if text is None else tuple(panda.parse_joint_angles(text, "--home-q"))


def _workspace(args: argparse.Namespace):
    """The --workspace-lo/--workspace-hi box (either falls back to the bench's), or None."""
    from topofold.errors import TopofoldError
    from topofold_control.arm import Workspace

    given = {k: getattr(args, f"workspace_{k}", None) for k in ("lo", "hi")}
    if all(v is None for v in given.values()):
        return None
    corners = {}
    for k, text in given.items():
        if text is None:
            corners[k] = getattr(Workspace(), k)
            continue
        try:
            values = tuple(float(v) for v in text.replace(" ", "").strip("[]").split(","))
        except ValueError:
            values = ()
        if len(values) != 3:
            raise TopofoldError(f"--workspace-{k} {text!r}: give x,y,z in m (table frame), "
                                f"e.g. --workspace-{k}=-0.4,-0.3,0.0")
        corners[k] = values
    return Workspace(corners["lo"], corners["hi"])  # a lo above its hi: said by Workspace


def run(args: argparse.Namespace) -> int:
    unknown = [s for s in args.skip if s not in CHECKS]
    if unknown:
        from topofold.errors import TopofoldError

        raise TopofoldError(f"no check called {', '.join(unknown)} (checks: "
                            f"{', '.join(CHECKS)})")
    names = [n for n in CHECKS if n not in args.skip]
    extra: dict[str, Callable[[], Check]] = {}
    if args.calibration is not None:
        extra["calibration"] = lambda: check_calibration(args.calibration)
    if args.camera is not None:
        extra["camera"] = lambda: check_camera(args.camera, args.calibration)
    if getattr(args, "robot_base", None) is not None:
        extra["robot_base"] = lambda: check_robot_base(args.robot_base)
    if args.calibration is not None and getattr(args, "robot_base", None) is not None:
        home_q = _home_q(args)  # a bad --home-q is the command's error, not a check's
        workspace = _workspace(args)  # so is a bad box
        extra["cell"] = lambda: check_cell(args.calibration, args.robot_base, home_q,
                                           workspace)
    if not names and not extra:
        from topofold.errors import TopofoldError

        raise TopofoldError("every check is skipped: nothing to say")
    checks = run_checks(names, extra)
    failed = any(c.status == FAIL for c in checks)
    if args.json:
        print(json.dumps({"ok": not failed, "checks": [asdict(c) for c in checks]}, indent=2))
    else:
        width = max(len(c.name) for c in checks)
        for c in checks:
            print(f"{c.status:>4}  {c.name:<{width}}  {c.detail}")
            if c.fix and c.status != OK:
                print(f"{'':>4}  {'':<{width}}  -> {c.fix}")
        print("ready" if not failed else "not ready: fix the FAIL lines above")
    return 1 if failed else 0
