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
