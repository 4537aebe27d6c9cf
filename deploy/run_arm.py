"""Drive the arm (simulated by default) with a policy: `python deploy/run_arm.py`.

    python deploy/run_arm.py                                   # the simulator's twin, its camera,
                                                               # one bounded episode, success reported
    python deploy/run_arm.py --policy=exports/sim --task=real/open_drawer
    python deploy/run_arm.py --robot=serial --port=/dev/ttyACM0 --camera=http://PHONE:4747/video \\
        --calibration=calibration.json --policy=exports/arm --instruction "pick up the ball ..."
    python deploy/run_arm.py --robot=serial ... --dry-run      # no port opened, pulses printed
    python deploy/run_arm.py ... --policy=ws://gpu-box:8765 --token-file=token.txt
    python deploy/run_arm.py --async --policy-delay-ms=200     # asynchronous inference (the sim's
                                                               # lookahead expert, slowed to 200 ms)

--policy: an exported folder (python -m evla_jax.export), ws://HOST:PORT (deploy/serve_policy.py),
'expert' (the simulator's scripted expert) or 'auto' (default: $EVLA_POLICY or exports/default if
it exists, else the expert on the simulated arm). Press q, space or Esc (or send SIGINT/SIGTERM)
to stop: the arm holds, then its servos are relaxed. --async runs the policy in a thread while
the arm executes its queue (deploy/async_controller.py; --async=sync is the stop-and-go
baseline through the same loop) and reports the ticks without a new target and the duration.
Exit status 0 when the episode ended normally, 1 on a fault (camera lost, serial link lost, IK
failing) or a bad argument (one line naming it and the fix; --debug or EVLA_DEBUG=1 shows the
traceback). The rate printed at the end is the one achieved; without --realtime the simulated arm
runs unpaced.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from evla_jax import cli  # noqa: E402  (first: quiets the imports below)

cli.quiet()

STOP_KEYS = ("q", " ", "\x1b")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description="run a policy on the EverydayVLA arm (simulated by default)")
    p.add_argument("--robot", choices=("sim", "serial"), default="sim")
    p.add_argument("--port", default="/dev/ttyACM0", help="serial port of the arm's Arduino")
    p.add_argument("--camera", default=None, help="'sim', an OpenCV index, or DroidCam's http://IP:4747/video")
    p.add_argument("--instruction", default=None, help="default: the simulated task's instruction")
    p.add_argument("--policy", default="auto")
    p.add_argument("--token", default=None, help="shared token of a ws:// policy server")
    p.add_argument("--token-file", default=None)
    p.add_argument("--task", default="real/pick_ball_away", help="simulated task (suite/name)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--calibration", default=None, help="servo calibration JSON (deploy/calibration.py)")
    p.add_argument("--ik", choices=("ikpy", "jax"), default="ikpy")
    p.add_argument("--hz", type=float, default=10.0)
    p.add_argument("--max-steps", type=int, default=None, help="default: the task's limit (sim) or 600")
    p.add_argument("--camera-max-age", type=float, default=0.3, help="s; older frames are refused")
    p.add_argument("--realtime", action="store_true", help="hold --hz on the simulated arm too")
    p.add_argument("--dry-run", action="store_true", help="serial: open no port, print the pulses")
    p.add_argument("--report", default=None, help="write the episode report as JSON here")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--async", dest="asynchronous", nargs="?", const="async", default=None, choices=("async", "sync"),
                   help="asynchronous inference (=sync: the same loop asking only when the queue is empty)")
    p.add_argument("--sim-image-size", type=int, default=128,
                   help="camera frame size of the simulated arm when the policy takes no images (the expert)")
    p.add_argument("--max-chunk-age", type=float, default=1.0,
                   help="s; --async drops a chunk whose observation is older than this when it arrives")
    p.add_argument("--policy-delay-ms", type=float, default=0.0,
                   help="make every policy call take at least this long (a slow GPU or link stand-in)")
    from evla_jax.actions.names import NAMES as ENSEMBLERS  # the one list (no jax import)

    p.add_argument("--ensembler", choices=ENSEMBLERS, default=None,
                   help="the ensembler the exported --policy must carry (it is compiled into the export: "
                        "python -m evla_jax.export --ensembler NAME [--ensembler-config JSON]); default: the export's")
    p.add_argument("--debug", action="store_true", help="tracebacks instead of one-line errors (or EVLA_DEBUG=1)")
    return p.parse_args(argv)


SERIAL_GLOBS = ("/dev/ttyACM*", "/dev/ttyUSB*", "/dev/cu.usbmodem*", "/dev/cu.usbserial*")


def check_arguments(a) -> None:
    """What can be checked before anything slow is loaded: the serial port exists, the
    --policy folder exists. Raises ValueError naming the problem and the fix."""
    if a.robot == "serial" and not a.dry_run and "://" not in a.port and os.name != "nt" \
            and not os.path.exists(a.port):
        import glob

        present = sorted(p for g in SERIAL_GLOBS for p in glob.glob(g))
        raise ValueError(f"serial port {a.port} does not exist: plug in the arm's Arduino and pass its port "
                         f"with --port (present: {', '.join(present) or 'none'}), or use --dry-run")
    for flag, value, ok, want in (("--hz", a.hz, a.hz > 0, "a rate > 0, e.g. --hz=10"),
                                  ("--max-steps", a.max_steps, a.max_steps is None or a.max_steps >= 1, "a count >= 1"),
                                  ("--camera-max-age", a.camera_max_age, a.camera_max_age > 0, "seconds > 0"),
                                  ("--sim-image-size", a.sim_image_size, a.sim_image_size >= 8, "pixels >= 8"),
                                  ("--max-chunk-age", a.max_chunk_age, a.max_chunk_age > 0, "seconds > 0"),
                                  ("--policy-delay-ms", a.policy_delay_ms, a.policy_delay_ms >= 0, "ms >= 0"),
                                  ("--seed", a.seed, a.seed >= 0, "an integer >= 0")):
        if not ok or value != value:  # value != value: NaN
            raise ValueError(f"{flag}={value}: pass {want}")
    spec = a.policy
    if spec not in ("auto", "expert") and not spec.startswith(("ws://", "wss://")) and not os.path.isdir(spec):
        raise ValueError(f"--policy={spec}: no such folder; export one first (python -m evla_jax.export "
                         f"--checkpoint=RUN_DIR --out={spec}), or pass ws://HOST:PORT, expert or auto")
    manifest = os.path.join(spec, "manifest.json")
    if getattr(a, "ensembler", None) and os.path.isfile(manifest):
        try:
            with open(manifest) as f:
                has = (json.load(f).get("policy") or {}).get("ensembler")
        except (ValueError, AttributeError):
            raise ValueError(f"--policy={spec}: its manifest.json is not a valid export manifest; re-export "
                             f"it (python -m evla_jax.export --checkpoint=RUN_DIR --out={spec} --overwrite)") from None
        if has != a.ensembler:
            raise ValueError(f"--ensembler={a.ensembler}: the export {spec} carries {has!r} (compiled in); re-export "
                             f"with python -m evla_jax.export --checkpoint=RUN_DIR --out=DIR --ensembler={a.ensembler} "
                             f"(calibrated thresholds: --ensembler-config JSON), or drop --ensembler")


def async_options(a, robot, policy, cfg, held: dict):
    """--async / --policy-delay-ms: the lookahead expert instead of the one-step expert (async
    needs chunks), the slowed policy, the async loop's config (always real time: a latency is
    counted in control ticks)."""
    from deploy.async_controller import AsyncLoopConfig
    from deploy.lookahead import LookaheadExpert, SlowPolicy
    from deploy.policy import ExpertPolicy

    if a.asynchronous and isinstance(policy, ExpertPolicy):
        policy.close()
        policy = held["policy"] = LookaheadExpert(robot)
    if a.policy_delay_ms < 0:
        raise SystemExit(f"--policy-delay-ms={a.policy_delay_ms}: use a delay >= 0 ms")
    if a.policy_delay_ms > 0:
        policy = held["policy"] = SlowPolicy(policy, a.policy_delay_ms / 1e3)
    if a.asynchronous:
        if a.max_chunk_age <= 0:
            raise SystemExit(f"--max-chunk-age={a.max_chunk_age}: use a bound > 0 s (default 1.0)")
        cfg = AsyncLoopConfig(**{**vars(cfg), "realtime": True}, sync=a.asynchronous == "sync",
                              max_chunk_age_s=a.max_chunk_age)
    return policy, cfg


def build(a, held: dict, log=print):
    """(robot, camera, policy, ik, instruction, loop config) from the command line. What needs
    cleaning up is put in `held` as soon as it exists. The policy is loaded and warmed up before
    the arm connects, so a slow first compile never leaves connected servos waiting."""
    import numpy as np

    from deploy.arm import DryRunArm, SerialArm, SimArm
    from deploy.calibration import Calibration, default_calibration
    from deploy.camera import make_camera
    from deploy.controller import LoopConfig
    from deploy.ik import IKSolver
    from deploy.policy import default_policy_dir, make_policy

    cal = Calibration.load(a.calibration) if a.calibration else None
    token = open(a.token_file).read().strip() if a.token_file else a.token
    camera_spec = a.camera or ("sim" if a.robot == "sim" else None)
    if camera_spec is None:
        raise SystemExit("--robot=serial needs --camera (DroidCam's http://PHONE_IP:4747/video or an OpenCV index)")
    expert = a.policy == "expert" or (a.policy == "auto" and default_policy_dir() is None)
    if expert and a.robot != "sim":
        raise SystemExit("the scripted expert only drives --robot=sim: pass --policy=EXPORT_DIR or ws://HOST:PORT")
    policy = None
    if not expert:
        policy = held["policy"] = make_policy(a.policy, token=token)
        warm = np.zeros((policy.input_size, policy.input_size, 3), np.uint8)
        policy.infer(warm, "warm up", np.zeros(8, np.float32))  # compiles; reset() at the start clears it
    if a.robot == "sim":
        robot = SimArm(a.task, image_size=policy.input_size if policy else a.sim_image_size, seed=a.seed)
        if a.dry_run:
            log("--dry-run has no effect on the simulated arm")
    elif a.dry_run:
        robot = DryRunArm(cal, log=None if a.quiet else log)
    else:
        if cal is None:
            log("no --calibration: using nominal servo values (write real ones with deploy/calibration.py)")
        robot = SerialArm(a.port, cal or default_calibration())
    held["robot"] = robot
    robot.connect()
    camera = held["camera"] = make_camera(camera_spec, sim_render=getattr(robot, "render", None)).start()
    if policy is None:
        policy = held["policy"] = make_policy("expert", robot=robot)
    instruction = a.instruction or getattr(robot, "instruction", None)
    if not instruction:
        raise SystemExit('--instruction is needed, e.g. --instruction "pick up the ball and place it to the left"')
    max_steps = a.max_steps or getattr(robot, "max_steps", 600)
    cfg = LoopConfig(hz=a.hz, realtime=a.realtime or a.robot == "serial", max_steps=max_steps,
                     camera_max_age_s=a.camera_max_age, print_every=0 if a.quiet else 10)
    if a.asynchronous or a.policy_delay_ms:
        policy, cfg = async_options(a, robot, policy, cfg, held)
    return robot, camera, policy, IKSolver(backend=a.ik), instruction, cfg


def main(argv=None) -> int:
    a = parse_args(argv)
    check_arguments(a)
    from deploy.controller import ControlLoop
    from deploy.keyboard import KeyReader

    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    held: dict = {}
    try:
        robot, camera, policy, ik, instruction, cfg = build(a, held)
        rate = (f"{cfg.hz:g} Hz" if cfg.realtime
                else f"unpaced, as fast as the simulator goes (--realtime holds {cfg.hz:g} Hz)")
        print(f"robot: {robot.name}\ncamera: {camera.name}\npolicy: {policy.name} ({policy.action_mode} actions)\n"
              f"ik: {ik.backend}\ninstruction: {instruction!r}\nrate: {rate}, at most {cfg.max_steps} steps; "
              f"press q to stop")
        with KeyReader() as keys:
            def should_stop():
                return stop["flag"] or any(k in STOP_KEYS for k in keys.poll())

            loop = ControlLoop
            if a.asynchronous:
                from deploy.async_controller import AsyncControlLoop as loop
            report = loop(robot, camera, policy, ik, instruction, cfg, stop=should_stop).run()
        print(report.summary())
        print(f"rate achieved: {report.hz:.1f} Hz over {report.steps} steps"
              + (f" (target {cfg.hz:g} Hz)" if cfg.realtime else " (unpaced)"))
        if report.success is not None:
            print(f"success: {report.success}")
        if a.report:
            with open(a.report, "w") as f:
                json.dump({"robot": robot.name, "policy": policy.name, "instruction": instruction,
                           **vars(report)}, f, indent=2, default=str)
        fault = report.reason.startswith(("camera lost", "serial link lost", "ik"))
        return 1 if fault else 0
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if "camera" in held:
            held["camera"].stop()
        if "robot" in held:
            try:
                held["robot"].relax()
            except Exception as e:  # the link may be the thing that failed
                print(f"could not relax the servos: {e}")
            held["robot"].disconnect()
        if "policy" in held:
            held["policy"].close()


if __name__ == "__main__":
    cli.run(main, "run_arm.py")
