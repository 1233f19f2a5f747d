"""A plant of your own for the tubempc controller: the shipped ``lpv2`` system, written with
``zenoh`` and ``msgpack`` only (no tubempc), as the driver of a real machine would be.

    x+ = A(theta) x + B u + w,  A(theta) = [[1, 0.1], [0, 1 - 0.1 theta]],  B = [0, 0.0787]

At step k it publishes its ``tubempc.SystemState`` on ``tubempc/<agent>/state``, waits for the
``tubempc.SystemCommand`` answering k on ``tubempc/<agent>/cmd`` and applies its ``u``. Without
an answer within ``--timeout`` s (the state is re-sent every ``--resend`` s meanwhile) it applies
the safe input ``u = 0`` for that step and says so (``missed``). Run the controller first:

    tubempc controller --system lpv2 --robots a0 --artefact design.json --connect tcp/HOST:7447
    python examples/outside_plant.py --connect tcp/HOST:7447 --json
"""

import argparse
import hashlib
import json
import math
import random
import secrets
import sys
import threading
import time

import msgpack
import zenoh

TS, X0 = 0.1, (1.5, 0.0)  # lpv2 (the user's own numbers: tubempc/systems/lpv2.toml)
X_MAX, U_MAX, W_MAX = (3.0, 5.0), 2.0, 0.01  # |x_i| <= X_MAX[i], |u| <= U_MAX, |w_i| <= W_MAX
SAFE_U = 0.0  # the input applied when no command comes


def theta_at(k):  # the measured parameter (lpv2's schedule)
    return 5.05 + 4.95 * math.sin(0.05 * k)


def config(args):
    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    if not args.config:
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("connect/timeout_ms", str(int(args.wait * 1000)))  # wait for the router
    return conf


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--config", metavar="FILE", help="zenoh JSON5 config (e.g. credentials)")
    p.add_argument("--agent", default="a0")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0, help="seed of the disturbance w")
    p.add_argument("--timeout", type=float, default=2.0, help="s to wait for a command")
    p.add_argument("--resend", type=float, default=0.5, help="re-send an unanswered state [s]")
    p.add_argument("--period", type=float, default=0.0,
                   help="s per step (a real machine: TS = 0.1); 0: as fast as commands come")
    p.add_argument("--wait", type=float, default=60.0, help="s to wait for router/controller")
    p.add_argument("--json", action="store_true", help="print the run as JSON")
    args = p.parse_args(argv)
    rng, run = random.Random(args.seed), secrets.token_hex(8)  # run: this run's nonce
    base = f"tubempc/{args.agent}"
    inbox, arrived, now = {}, threading.Condition(), [0]  # k -> (command, payload); the step

    def on_cmd(sample):  # a zenoh thread: keep the first valid command answering this step
        raw = sample.payload.to_bytes()
        try:
            c = msgpack.unpackb(raw, raw=False)
            ok = (c["_t"] == "tubempc.SystemCommand" and c["robot"] == args.agent
                  and c["run"] == run and type(c["k"]) is int and len(c["u"]) == 1
                  and math.isfinite(float(c["u"][0])))
        except Exception:  # noqa: BLE001 - not a command of ours: ignored
            return
        with arrived:  # another run's, another step's (late, duplicated, forged): ignored
            if ok and c["k"] == now[0] and c["k"] not in inbox:
                inbox[c["k"]] = (c, raw)
                arrived.notify_all()

    session = zenoh.open(config(args))
    try:
        pub = session.declare_publisher(f"{base}/state", priority=zenoh.Priority.REAL_TIME,
                                        congestion_control=zenoh.CongestionControl.DROP)
        sub = session.declare_subscriber(f"{base}/cmd", on_cmd)
        token = session.liveliness().declare_token("tubempc/alive/plant")  # presence
        deadline = time.monotonic() + args.wait  # the controller is up when its token is
        while not any(r.ok for r in session.liveliness().get("tubempc/alive/controller$*",
                                                             timeout=1.0)):
            if time.monotonic() > deadline:
                sys.exit(f"no controller (tubempc/alive/controller*) within {args.wait} s")
            time.sleep(0.2)
        x, u_applied, applied, seq, log = list(X0), [], "", 0, []
        for k in range(args.steps + 1):
            done = k == args.steps
            state = {"_t": "tubempc.SystemState", "_v": 2, "robot": args.agent, "k": k,
                     "t": k * TS, "x": x, "theta": [theta_at(k)], "u_applied": u_applied,
                     "status": "done" if done else "ok", "run": run, "applied": applied}
            with arrived:
                now[0] = k
            t0, got = time.monotonic(), None
            t_end, t_next = t0 + args.timeout, t0 + args.period
            while got is None and time.monotonic() < t_end:  # publish, re-send if unanswered
                pub.put(msgpack.packb({**state, "seq": seq, "stamp_ns": time.time_ns()}))
                seq += 1
                if done:
                    break
                with arrived:
                    arrived.wait_for(lambda k=k: k in inbox,
                                     min(args.resend, max(0.0, t_end - time.monotonic())))
                    got = inbox.get(k)
            if done:
                log.append({"k": k, "x": x, "theta": [theta_at(k)]})
                break
            if got is None:  # no command for step k: the safe input, for this step only
                u_cmd, applied, status = SAFE_U, "", "missed"
            else:  # the same digest of the command applied that tubempc's own plant records
                cmd, raw = got
                u_cmd, status = float(cmd["u"][0]), cmd["status"]
                applied = hashlib.blake2b(raw, digest_size=8).hexdigest()
            log.append({"k": k, "x": x, "theta": [theta_at(k)], "u": [u_cmd], "status": status})
            u = max(-U_MAX, min(U_MAX, u_cmd))  # the actuator's own limits
            w = [rng.uniform(-W_MAX, W_MAX), rng.uniform(-W_MAX, W_MAX)]
            x = [x[0] + 0.1 * x[1] + w[0], (1 - 0.1 * theta_at(k)) * x[1] + 0.0787 * u + w[1]]
            u_applied = [u]
            time.sleep(max(0.0, t_next - time.monotonic()))  # the machine's period
        sub.undeclare()
        token.undeclare()
        time.sleep(0.1)  # let the last state leave
    finally:
        session.close()
    xs = [s["x"] for s in log]
    viol_x = sum(any(abs(v) > b for v, b in zip(xk, X_MAX)) for xk in xs)
    viol_u = sum(abs(s["u"][0]) > U_MAX + 1e-9 for s in log if "u" in s)
    missed = sum(s.get("status") == "missed" for s in log)
    result = {"agent": args.agent, "run": run, "steps": len(log) - 1, "missed": missed,
              "max_abs_x": [max(abs(xk[i]) for xk in xs) for i in range(2)],
              "violations": {"state": viol_x, "input": viol_u}, "states": log}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['steps']} steps, {missed} without a command, max |x| "
              f"{result['max_abs_x']}, violations {result['violations']}")
    return 0 if missed == 0 and viol_x + viol_u == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
