"""The serial link from the policy computer to the MePed's Arduino Mega.

Import the sub-modules directly; this package imports nothing, so that the robot's import path
stays torch + numpy (+ pyserial for ``serial_bridge``):

- ``protocol`` (numpy): the command and acknowledgement frames, their CRC and the stream parser;
- ``firmware_model``: the firmware's specified behaviour (state machine, watchdog), which the C core
  ``firmware/meped_servo_bridge/bridge_core.c`` implements and is tested against;
- ``serial_bridge`` (+ pyserial): the host side, ``SerialBridge``;
- ``fake_device``: the firmware model behind a pseudo-terminal, a stand-in for the board;
- ``sil``: the DNN-CPG sketch itself in simavr behind a virtual UART, in the loop with the MuJoCo robot.

``tools/make_firmware_config.py`` generates the firmware's joint-range header from the MJCF.
"""
