# The reference firmware's builds, without an IDE (see README.md beside this file).
#
#   make host        the core as a shared library for this machine (what the tests load)
#   make avr         the ATmega328P image, and its flash and RAM against 32 KB / 2 KB
#   make avr-timing  simavr's cycle counts of one PID tick and one TELEMETRY frame
#   make clean

CC ?= cc
CFLAGS_HOST = -std=c99 -O2 -Wall -Wextra -Werror -ffp-contract=off -fPIC
BUILD = build
CORE = core/fw.c
CORE_H = core/fw.h core/fw_limits.h

.PHONY: all host avr avr-timing clean
all: host

host: $(BUILD)/host/libdiffbot_fw.so

$(BUILD)/host/libdiffbot_fw.so: $(CORE) $(CORE_H)
	@mkdir -p $(@D)
	$(CC) $(CFLAGS_HOST) -shared -o $@ $(CORE)

clean:
	rm -rf $(BUILD)
