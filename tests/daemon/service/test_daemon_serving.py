"""``idcmmd run`` as a network citizen: one arm name, one daemon (issue 19, item 2), and a
banner that says where the session really is (item 7)."""

from __future__ import annotations

import os

from daemon_helpers import endpoint, free_port, idcmmd, session, wait_for

ARM = f"serve{os.getpid()}"


def test_a_second_daemon_with_the_same_arm_name_refuses_to_start_naming_the_first(tmp_path):
    port = free_port()
    first = idcmmd("run", "--emulate", "--arm", ARM, "--listen", endpoint(port))
    try:
        first.wait_stderr("publishing")
        with session(connect=[endpoint(port)]) as viewer:  # the first one is up and alive
            wait_for(lambda: list(viewer.liveliness().get(f"idcmm/{ARM}/alive", timeout=1)), 10)
        second = idcmmd("run", "--emulate", "--seed", "5", "--arm", ARM, "--mode", "client",
                        "--connect", endpoint(port))  # fmt: skip
        assert second.wait(30) == 2, second.stderr
        err = second.stderr.strip().splitlines()[-1]
        assert f"arm '{ARM}'" in err and "already publishes" in err and "--arm NAME" in err
        assert "its arm on /dev/pts/" in err  # names the other one
        # the first one never saw the second's tips
        other = idcmmd("run", "--emulate", "--seed", "5", "--arm", f"{ARM}-b", "--mode",
                       "client", "--connect", endpoint(port))  # fmt: skip
        other.wait_stderr("publishing")  # another name starts beside it
        assert other.stop() == 0, other.stderr
    finally:
        assert first.stop() == 0, first.stderr


def test_the_banner_names_the_endpoints_of_a_zenoh_config_file(tmp_path):
    port = free_port()
    conf = tmp_path / "z.json5"
    conf.write_text(
        f'{{ mode: "peer", listen: {{ endpoints: ["{endpoint(port)}"] }},'
        " scouting: { multicast: { enabled: false } } }"
    )
    run = idcmmd("run", "--emulate", "--arm", ARM, "--zenoh-config", str(conf))
    try:
        run.wait_stderr("publishing")
        banner = next(ln for ln in run.stderr.splitlines() if "publishing" in ln)
        assert f"zenoh peer listening on {endpoint(port)}" in banner, banner
        assert "7447" not in banner
    finally:
        assert run.stop() == 0, run.stderr
