# Build the MePed servo bridge for the Arduino Mega 2560 with Debian's toolchain:
#   apt-get install gcc-avr avr-libc arduino-core-avr arduino-mk
#   make                                   # -> build-mega-atmega2560/meped_servo_bridge.hex
#   make OBJDIR=/some/dir                  # build elsewhere
#   make upload MONITOR_PORT=/dev/ttyACM0  # flash it (avrdude)
# joint_config.h is generated from the MJCF: python tools/make_firmware_config.py
ARDUINO_DIR ?= /usr/share/arduino
ARDMK_DIR ?= /usr/share/arduino
TARGET = meped_servo_bridge
BOARD_TAG = mega
BOARD_SUB = atmega2560
ARDUINO_LIBS =
CFLAGS_STD = -std=gnu99
CXXFLAGS_STD = -std=gnu++11
CPPFLAGS += -Wall -Wextra
# Debian's arduino-core-avr 1.8.7 (WString.cpp) expects DECIMAL_DIG from <float.h> in C++, which
# Debian's avr-gcc 5.4 only defines for C99: supply it from the compiler's own predefined macro.
CXXFLAGS += -DDECIMAL_DIG=__DECIMAL_DIG__
include $(ARDMK_DIR)/Arduino.mk
