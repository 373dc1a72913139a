"""SIGTERM always stops a waiting process: the handler must not take a lock the interrupted main
thread may hold (``Event.set`` from a handler deadlocks against ``Event.wait`` in the same thread)."""
from __future__ import annotations

import random
import select
import signal
import subprocess
import sys

CHILD = r"""
import sys, threading, time
from cellctl.stopsignal import StopSignal

def spin():                      # another Python thread, so the GIL changes hands all the time
    while True:
        sum(range(500))
        time.sleep(0)

threading.Thread(target=spin, daemon=True).start()
stop = StopSignal()
print("READY", flush=True)
for n in range(int(sys.argv[1])):
    while not stop.wait(0.001):
        pass
    stop.clear()
    print(n, flush=True)
"""

SIGNALS = 2000   # the Event pattern hung within a few hundred signals in this loop


def test_every_sigterm_wakes_the_waiting_main_thread():
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(SIGNALS)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "READY"
        rng = random.Random(7)
        for i in range(SIGNALS):
            p.send_signal(signal.SIGTERM)
            ready, _, _ = select.select([p.stdout], [], [], 5.0)
            assert ready, f"the process did not wake up on SIGTERM number {i + 1}"
            assert p.stdout.readline().strip() == str(i)
            if rng.random() < 0.5:
                select.select([], [], [], rng.uniform(0, 0.002))
        assert p.wait(10) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
