/* main.c - the segment image of the netduinoplus2 board: provision, then run the 1 kHz loop. */
#include "board.h"

int main(void)
{
    if (board_init() != 0) {
        return 1;
    }
    board_run();
    return 0;
}
