<?xml version="1.0"?>
<!-- The OMAV's MAVLink 2 dialect: what the companion computer and the flight controller
     exchange. HEARTBEAT (from minimal.xml), COMMAND_LONG, COMMAND_ACK and HIGHRES_IMU (from
     common.xml) are copied with their standard names, ids, field names and types, so their
     CRC_EXTRA and wire layout are the standard ones (their enum annotations are dropped: they
     do not enter the CRC); OMAV_ACTUATOR_SETPOINT is this project's (the standard has no
     message for 12 rotor speeds and 6 tilts), in the 59100 range no public dialect uses.
     Code is generated from this file by build.rs (mavlink-bindgen). docs/protocols.md has the
     layouts. -->
<mavlink>
  <version>3</version>
  <dialect>0</dialect>
  <enums>
    <enum name="OMAV_FC_MODE">
      <description>The flight controller's mode, asked for in OMAV_ACTUATOR_SETPOINT and by COMMAND_LONG MAV_CMD_DO_SET_MODE (param2, the custom mode), reported in HEARTBEAT.custom_mode.</description>
      <entry value="0" name="OMAV_FC_MODE_OFFBOARD"><description>Rotor and tilt commands from the companion.</description></entry>
      <entry value="1" name="OMAV_FC_MODE_HOLD"><description>Position and attitude hold on the flight controller's own estimate.</description></entry>
      <entry value="2" name="OMAV_FC_MODE_LAND"><description>Descent at a fixed rate, then disarm.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="0" name="HEARTBEAT">
      <description>The heartbeat message shows that a system or component is present and responding (minimal.xml). The flight controller's custom_mode carries its OMAV_FC_MODE.</description>
      <field type="uint8_t" name="type">Vehicle or component type.</field>
      <field type="uint8_t" name="autopilot">Autopilot type / class.</field>
      <field type="uint8_t" name="base_mode">System mode bitmap.</field>
      <field type="uint32_t" name="custom_mode">A bitfield for use for autopilot-specific flags: the OMAV_FC_MODE.</field>
      <field type="uint8_t" name="system_status">System status flag.</field>
      <field type="uint8_t_mavlink_version" name="mavlink_version">MAVLink version, not writable by user, gets added by protocol because of magic data type: uint8_t_mavlink_version</field>
    </message>
    <message id="76" name="COMMAND_LONG">
      <description>Send a command with up to seven parameter values (common.xml). The bridge sends MAV_CMD_COMPONENT_ARM_DISARM (400; param1: 1 arm, 0 disarm) and MAV_CMD_DO_SET_MODE (176; param1: MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2: the OMAV_FC_MODE) on each change of what it asks for.</description>
      <field type="uint8_t" name="target_system">System which should execute the command</field>
      <field type="uint8_t" name="target_component">Component which should execute the command, 0 for all components</field>
      <field type="uint16_t" name="command">Command ID (of command to send).</field>
      <field type="uint8_t" name="confirmation">0: First transmission of this command. 1-255: Confirmation transmissions (e.g. for kill command)</field>
      <field type="float" name="param1">Parameter 1 (for the specific command).</field>
      <field type="float" name="param2">Parameter 2 (for the specific command).</field>
      <field type="float" name="param3">Parameter 3 (for the specific command).</field>
      <field type="float" name="param4">Parameter 4 (for the specific command).</field>
      <field type="float" name="param5">Parameter 5 (for the specific command).</field>
      <field type="float" name="param6">Parameter 6 (for the specific command).</field>
      <field type="float" name="param7">Parameter 7 (for the specific command).</field>
    </message>
    <message id="77" name="COMMAND_ACK">
      <description>Report status of a command (common.xml): the flight controller's answer to each COMMAND_LONG. The standard's extension fields (progress, result_param2, target_system, target_component) are not sent: a MAVLink 2 reader fills them with zeros.</description>
      <field type="uint16_t" name="command">Command ID (of acknowledged command).</field>
      <field type="uint8_t" name="result">Result of command (MAV_RESULT: 0 accepted, 2 denied, 3 unsupported).</field>
    </message>
    <message id="105" name="HIGHRES_IMU">
      <description>The IMU readings in SI units in NED body frame (common.xml).</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp (time since system boot).</field>
      <field type="float" name="xacc" units="m/s/s">X acceleration</field>
      <field type="float" name="yacc" units="m/s/s">Y acceleration</field>
      <field type="float" name="zacc" units="m/s/s">Z acceleration</field>
      <field type="float" name="xgyro" units="rad/s">Angular speed around X axis</field>
      <field type="float" name="ygyro" units="rad/s">Angular speed around Y axis</field>
      <field type="float" name="zgyro" units="rad/s">Angular speed around Z axis</field>
      <field type="float" name="xmag" units="gauss">X Magnetic field</field>
      <field type="float" name="ymag" units="gauss">Y Magnetic field</field>
      <field type="float" name="zmag" units="gauss">Z Magnetic field</field>
      <field type="float" name="abs_pressure" units="hPa">Absolute pressure</field>
      <field type="float" name="diff_pressure" units="hPa">Differential pressure</field>
      <field type="float" name="pressure_alt">Altitude calculated from pressure</field>
      <field type="float" name="temperature" units="degC">Temperature</field>
      <field type="uint16_t" name="fields_updated">Bitmap for fields that have updated since last message</field>
    </message>
    <message id="59100" name="OMAV_ACTUATOR_SETPOINT">
      <description>The actuator bridge's command to the flight controller at the control rate: 12 rotor speeds, 6 tilt angles, the mode asked for and the hold offset a failsafe should use.</description>
      <field type="uint64_t" name="time_usec" units="us">Stack time of the command (simulated or monotonic).</field>
      <field type="uint64_t" name="origin_usec" units="us">Monotonic time of the newest sensor sample behind it (end-to-end latency).</field>
      <field type="float[12]" name="rotor_speed" units="rad/s">Rotor speeds, upper and lower rotor of each arm in turn.</field>
      <field type="float[6]" name="tilt" units="rad">Tilt angle of each arm.</field>
      <field type="float[3]" name="hold_offset" units="m">Where a HOLD holds, relative to the position when it engaged, world frame (backed off from the surface).</field>
      <field type="uint8_t" name="armed">1: armed; 0: rotors stopped.</field>
      <field type="uint8_t" name="fc_mode" enum="OMAV_FC_MODE">The mode asked for.</field>
    </message>
  </messages>
</mavlink>
