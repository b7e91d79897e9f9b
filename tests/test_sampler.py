"""The breakdown's classification of a sample (sitl/tools/sampler.py), on stacks as the sampler sees them."""

from __future__ import annotations

from sitl.tools.sampler import LOOPS, OUTSIDE, classify

SIM_RUN = ("/x/sitl/vehicle/sim.py", "run", "")


def test_the_simulator_waiting_for_the_autopilot_to_connect_is_start_up_not_decoding():
    accept = [("/usr/lib/python3.11/socket.py", "accept", "        fd, addr = self._accept()"),
              ("/x/autopilot/mavlink/link.py", "accept", ""), ("/x/sitl/vehicle/sim.py", "_await_autopilot", ""),
              SIM_RUN]
    assert classify(accept, LOOPS["sim"]) == OUTSIDE
    # the same call inside the stepping loop is the link's
    assert classify([accept[1], SIM_RUN], LOOPS["sim"]) == "mavlink decode"


def test_waits_encoding_and_decoding_in_the_stepping_loop():
    wait = [("/x/sitl/vehicle/sim.py", "_await_actuators", "            ready, _, _ = select.select([self.link], [], [], timeout)"),
            SIM_RUN]
    assert classify(wait, LOOPS["sim"]) == "socket wait"
    poll = [("/x/autopilot/mavlink/link.py", "wait", "                os.sched_yield()"),
            ("/x/sitl/vehicle/sim.py", "_await_actuators", "            ready = self._waiter.wait([self.link], timeout)"),
            SIM_RUN]
    assert classify(poll, LOOPS["sim"]) == "socket wait"  # link.Waiter polling between its select(0)s
    pack = [("/x/autopilot/mavlink/link.py", "pack", ""), ("/x/autopilot/mavlink/link.py", "send_all", ""),
            ("/x/sitl/vehicle/sim.py", "_send_sensors", ""), SIM_RUN]
    assert classify(pack, LOOPS["sim"]) == "mavlink encode"
    assert classify([("/x/autopilot/mavlink/link.py", "_decode_v2", ""), SIM_RUN], LOOPS["sim"]) == "mavlink decode"
    assert classify([("/x/sitl/vehicle/dynamics.py", "step", ""), SIM_RUN], None) == "physics"


def test_the_bench_times_unprofiled_flights_and_scales_the_profiled_breakdown_to_them():
    from sitl.tools.bench_sitl import median_row

    def row(rtf, breakdown=None):
        return {"config": "truth", "rtf": rtf, "wall_s": 60.0 / rtf, "sim_s": 60.0, "fly_wall_s": 9.0, "held_s": 1.0,
                "rmse_m": 0.04, "solve_ms_total": 500.0, "breakdown_ms_per_sim_s": breakdown or {}}

    # the profiled flight ran at 8x: 125 ms of wall time per simulated second, 25 of them solving
    profiled = row(8.0, {"sim": {"physics": 50.0, "socket wait": 75.0},
                         "autopilot": {"nmpc solve": 25.0, "control tick": 60.0, "socket wait": 40.0}})
    out = median_row([row(9.0), row(10.0), row(12.0)], profiled)
    assert out["rtf"] == 10.0 and out["flights"] == 3 and out["profiled_rtf"] == 8.0
    assert out["rtf_flights"] == [9.0, 10.0, 12.0]
    # each process's breakdown adds up to the timed flights' 100 ms per simulated second, in the same shares
    for cats in out["breakdown_ms_per_sim_s"].values():
        assert abs(sum(cats.values()) - 100.0) < 1e-9
    assert abs(out["breakdown_ms_per_sim_s"]["autopilot"]["nmpc solve"] - 20.0) < 1e-9
    assert abs(out["solve_share"] - 0.2) < 1e-9


def test_the_bench_says_what_host_it_ran_on_first():
    from sitl.tools.bench_sitl import host_figures, host_line

    host = host_figures() | host_figures("after")
    assert host["cores"] >= 1 and host["reference_ms_before"] > 0 and host["reference_ms_after"] > 0
    line = host_line(host | {"load_1min_before": 0.5, "load_1min_after": 1.25})
    assert line.startswith(f"host: {host['cores']} cores; load 0.50 before and 1.25 after;")
    assert f"took {host['reference_ms_before']:.0f} before and {host['reference_ms_after']:.0f} after (ms" in line
    # before the flights only what was measured; no load average (not on every system): n/a
    line = host_line({"cores": 2, "load_1min_before": None, "reference_ms_before": 100.0})
    assert "load n/a;" in line and "took 100 before (ms" in line
