"""An independent Dynamixel Protocol 2.0 master (ROBOTIS's dynamixel_sdk) against the rig's
emulated servos on their pseudo-terminal: broadcast ping, reads, writes the servos must refuse,
the torque on, a sync write of goals and sync reads of the positions until the arm has moved
to them. Prints one JSON line for tools/omav/tests/wire.rs."""
import json
import sys
import time

from dynamixel_sdk import (COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler,
                           PortHandler)

IDS = [1, 2, 3]
GOAL, PRESENT, TORQUE, MODEL = 116, 132, 64, 0

port = PortHandler(sys.argv[1])
assert port.openPort(), "cannot open " + sys.argv[1]
assert port.setBaudRate(1000000)
ph = PacketHandler(2.0)
out = {}

found, res = ph.broadcastPing(port)
out["ping"] = {"result": res, "found": {str(k): v for k, v in sorted(found.items())}}
model, res, err = ph.read2ByteTxRx(port, 1, MODEL)
out["model_1"] = [model, res, err]


def positions():
    rd = GroupSyncRead(port, ph, PRESENT, 4)
    for i in IDS:
        rd.addParam(i)
    res = rd.txRxPacket()
    got = [rd.getData(i, PRESENT, 4) if rd.isAvailable(i, PRESENT, 4) else None for i in IDS]
    return res, got


res, start = positions()
out["start"] = {"result": res, "positions": start}
# What an X-series refuses: a present value written, a goal past a turn.
res, err = ph.write4ByteTxRx(port, 1, PRESENT, 0)
out["write_present"] = [res, err]
res, err = ph.write4ByteTxRx(port, 1, GOAL, 5000)
out["goal_past_a_turn"] = [res, err]
for i in IDS:
    res, err = ph.write1ByteTxRx(port, i, TORQUE, 1)
    out.setdefault("torque", []).append([res, err])
# Each joint 60 counts (5.3 deg) on from where it stood, in one sync write.
wr = GroupSyncWrite(port, ph, GOAL, 4)
goals = [p + 60 for p in start]
for i, g in zip(IDS, goals):
    wr.addParam(i, list(int(g).to_bytes(4, "little", signed=True)))
out["sync_write"] = wr.txPacket()
t0 = time.time()
last = start
while time.time() - t0 < 3.0:
    res, last = positions()
    if res == COMM_SUCCESS and all(p is not None and abs(p - g) <= 2 for p, g in zip(last, goals)):
        break
    time.sleep(0.02)
out["goals"] = goals
out["end"] = {"result": res, "positions": last, "after_s": round(time.time() - t0, 3)}
out["comm_success"] = COMM_SUCCESS
print(json.dumps(out))
port.closePort()
