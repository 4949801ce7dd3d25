"""An independent EtherCAT master (pysoem, the SOEM library) against the simulated Rokubi:
discover, read the identity and SDO 0x1018:04, map the process data, go to OP, exchange
process data. Prints one JSON line for tools/omav/tests/wire.rs."""
import json
import struct
import sys

import pysoem

m = pysoem.Master()
m.open(sys.argv[1])
found = m.config_init()
s = m.slaves[0]
serial = struct.unpack("<I", s.sdo_read(0x1018, 4))[0]
m.config_map()
m.state_check(pysoem.SAFEOP_STATE, 50000)
m.state = pysoem.OP_STATE
m.write_state()
for _ in range(200):
    m.send_processdata()
    m.receive_processdata(2000)
    if m.state_check(pysoem.OP_STATE, 5000) == pysoem.OP_STATE:
        break
m.send_processdata()
wkc = m.receive_processdata(2000)
fz = struct.unpack("<f", bytes(s.input[13:17]))[0]
print(json.dumps({"found": found, "name": s.name, "vendor": s.man, "product": s.id, "serial": serial,
                  "inputs": len(s.input), "outputs": len(s.output), "state": m.read_state(),
                  "wkc": wkc, "expected_wkc": m.expected_wkc, "fz": fz}))
m.close()
