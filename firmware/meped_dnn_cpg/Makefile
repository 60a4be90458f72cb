# Build the MePed DNN-CPG firmware for the Arduino Mega 2560 with Debian's toolchain:
#   apt-get install gcc-avr avr-libc arduino-core-avr arduino-mk
#   python recipes/export.py formats=[c]                  # -> outputs/export/dnn_cpg_c/ (the policy)
#   make MODEL_DIR=../../outputs/export/dnn_cpg_c         # -> build-mega-atmega2560/meped_dnn_cpg.hex
#   make upload MODEL_DIR=... MONITOR_PORT=/dev/ttyACM0   # flash it (avrdude)
# The runtime (dnn_cpg.c) and the motion core are this folder's; the model header comes from the
# export; joint ranges and servo calibration from ../meped_servo_bridge. sim_main.c (the policy alone,
# meped_rl.export.c.avr) and sil_host.c (the whole sketch behind a virtual UART, meped_rl.bridge.sil) are the
# simavr harnesses, not part of the firmware.
MODEL_DIR ?= ../../outputs/export/dnn_cpg_c
ifeq ($(wildcard $(MODEL_DIR)/dnn_cpg_model.h),)
$(error no $(MODEL_DIR)/dnn_cpg_model.h: export the policy first (python recipes/export.py formats=[c]) and pass MODEL_DIR)
endif
ARDUINO_DIR ?= /usr/share/arduino
ARDMK_DIR ?= /usr/share/arduino
TARGET = meped_dnn_cpg
BOARD_TAG = mega
BOARD_SUB = atmega2560
ARDUINO_LIBS =
LOCAL_C_SRCS = dnn_cpg.c motion_core.c bridge_core.c
CFLAGS_STD = -std=gnu99
CXXFLAGS_STD = -std=gnu++11
CPPFLAGS += -Wall -Wextra -I$(abspath $(MODEL_DIR)) -I$(abspath ../meped_servo_bridge)
# -O2, measured: arduino-mk's default -Os (after any -O2 here) runs the policy's step 1.2 ms slower.
OPTIMIZATION_LEVEL = 2
# A motion frame (66 bytes for the default policy) must fit the receive buffer while a policy step runs.
CPPFLAGS += -DSERIAL_RX_BUFFER_SIZE=256
# Debian's arduino-core-avr 1.8.7 (WString.cpp) expects DECIMAL_DIG from <float.h> in C++ (see
# ../meped_servo_bridge/Makefile).
CXXFLAGS += -DDECIMAL_DIG=__DECIMAL_DIG__
vpath bridge_core.c ../meped_servo_bridge
include $(ARDMK_DIR)/Arduino.mk
