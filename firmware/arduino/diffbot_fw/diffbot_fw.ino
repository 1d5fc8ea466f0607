// The reference firmware as an Arduino sketch (Uno / Nano, ATmega328P at 16 MHz).
// Everything is in board_328p.c and src/core (a symbolic link to firmware/core, which
// the IDE follows on Linux and macOS; on Windows copy firmware/core there); this file
// only hands the Arduino core's setup()/loop() to it. The board file takes Timer0 for the motor PWM, so millis()
// and delay() do not work in this sketch, and it drives the UART itself: do not use Serial.
#include "board_328p.h"

void setup() { board_setup(); }

void loop() { board_loop(); }
