/* The ATmega328P board (Arduino Uno / Nano class) around the firmware core. */
#ifndef BOARD_328P_H
#define BOARD_328P_H

#ifdef __cplusplus
extern "C" {
#endif

void board_setup(void);
void board_loop(void); /* one pass of the main loop; call it forever */

#ifdef __cplusplus
}
#endif

#endif
