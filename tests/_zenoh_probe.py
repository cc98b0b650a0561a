"""A Zenoh session for the authenticated-profile tests, run as its own process (in a
network namespace): ``listen`` opens the master station's real configuration
(:func:`teleop.channel.transport.zenoh_config` of a scenario) and reports every sample
that reaches it; ``attack`` connects with the given credentials, subscribes to both
roles' keys, puts a tagged payload on every key of the run, and reports what it heard.
Each prints one JSON line on stdout."""

from __future__ import annotations

import json
import sys
import time


def listen(scenario: str, seconds: float) -> None:
    import zenoh
    from teleop.channel.transport import zenoh_config
    from teleop.common.runtime.scenario import load_scenario

    sc = load_scenario(scenario)
    p = sc.transport.key_prefix
    got: list[list[str]] = []
    with zenoh.open(zenoh_config(sc.transport, "master", sc.base_dir)) as s:
        for role in ("master", "slave"):
            s.declare_subscriber(f"{p}/{role}/**",
                                 lambda x: got.append([str(x.key_expr), x.payload.to_bytes().decode()]))
        pub = s.declare_publisher(f"{p}/master/state")
        print(json.dumps({"ready": True}), flush=True)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            pub.put(b"genuine")
            time.sleep(0.05)
    print(json.dumps({"got": got}), flush=True)


def attack(endpoint: str, prefix: str, tag: str, ca: str, cert: str, key: str) -> None:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")  # attackers do not meet each other
    tls = {"verify_name_on_connect": False}
    if ca:
        tls["root_ca_certificate"] = ca
    if cert:
        tls.update(connect_certificate=cert, connect_private_key=key, enable_mtls=True)
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    heard = 0
    try:
        s = zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001  (refused at open: that is the answer)
        print(json.dumps({"tag": tag, "peers": 0, "heard": 0, "open_error": str(exc)[:200]}), flush=True)
        return
    with s:
        def count(sample: zenoh.Sample) -> None:
            nonlocal heard
            if sample.payload.to_bytes() == b"genuine":  # the master station's states
                heard += 1

        for role in ("master", "slave"):
            s.declare_subscriber(f"{prefix}/{role}/**", count)
        time.sleep(1.5)
        peers = len(list(s.info.peers_zid())) + len(list(s.info.routers_zid()))
        for _ in range(5):
            for role in ("master", "slave"):
                for kind in ("state", "ctl"):
                    s.put(f"{prefix}/{role}/{kind}", f"{tag}".encode())
            time.sleep(0.1)
        time.sleep(0.8)
    print(json.dumps({"tag": tag, "peers": peers, "heard": heard}), flush=True)


if __name__ == "__main__":
    if sys.argv[1] == "listen":
        listen(sys.argv[2], float(sys.argv[3]))
    else:
        attack(*sys.argv[2:8])
