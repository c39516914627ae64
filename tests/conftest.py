"""Settings every test starts from."""

import os

# A risk map waits for the reasoner at most ARAS_REASON_WAIT_MS (30 ms by default) and then maps without it. How
# long the embedded reasoner takes depends on how busy the machine is, so tests that check what a map makes of a
# reasoner's answer would depend on it: they wait for the answer. The tests of the asynchronous path set their
# own wait (tests/service/test_async_reasoning.py); services started for a test inherit this.
os.environ.setdefault("ARAS_REASON_WAIT_MS", "10000")
