/* semihost.c - ARM semihosting calls; see semihost.h. */
#include "semihost.h"

#define SYS_OPEN 0x01
#define SYS_CLOSE 0x02
#define SYS_WRITE0 0x04
#define SYS_WRITE 0x05
#define SYS_READ 0x06
#define SYS_GET_CMDLINE 0x15
#define SYS_EXIT 0x18
#define ADP_STOPPED_APPLICATION_EXIT 0x20026u
#define ADP_STOPPED_RUN_TIME_ERROR 0x20023u

static int call(int op, uintptr_t arg)
{
    int result;
    __asm__ __volatile__("mov r0, %1\n\tmov r1, %2\n\tbkpt 0xab\n\tmov %0, r0"
                         : "=r"(result)
                         : "r"(op), "r"(arg)
                         : "r0", "r1", "memory");
    return result;
}

void sh_write0(const char *text)
{
    (void)call(SYS_WRITE0, (uintptr_t)text);
}

void sh_write_u32(uint32_t value)
{
    char digits[11];
    int i = 10;
    digits[i] = '\0';
    do {
        digits[--i] = (char)('0' + (int)(value % 10u));
        value /= 10u;
    } while (value != 0u);
    sh_write0(digits + i);
}

void sh_exit(int status)
{
    (void)call(SYS_EXIT, status == 0 ? ADP_STOPPED_APPLICATION_EXIT : ADP_STOPPED_RUN_TIME_ERROR);
    for (;;) {
    }
}

int sh_cmdline(char *buf, size_t cap)
{
    uintptr_t block[2];
    block[0] = (uintptr_t)buf;
    block[1] = (uintptr_t)cap;
    if (call(SYS_GET_CMDLINE, (uintptr_t)block) != 0) {
        return -1;
    }
    return (int)block[1];
}

int sh_open(const char *path, int mode)
{
    uintptr_t block[3];
    size_t n = 0u;
    while (path[n] != '\0') {
        ++n;
    }
    block[0] = (uintptr_t)path;
    block[1] = (uintptr_t)mode;
    block[2] = (uintptr_t)n;
    return call(SYS_OPEN, (uintptr_t)block);
}

int sh_read(int handle, void *buf, size_t n)
{
    uintptr_t block[3];
    int left;
    block[0] = (uintptr_t)handle;
    block[1] = (uintptr_t)buf;
    block[2] = (uintptr_t)n;
    left = call(SYS_READ, (uintptr_t)block); /* the number of bytes NOT read */
    return left < 0 || (size_t)left > n ? -1 : (int)(n - (size_t)left);
}

int sh_write(int handle, const void *buf, size_t n)
{
    uintptr_t block[3];
    block[0] = (uintptr_t)handle;
    block[1] = (uintptr_t)buf;
    block[2] = (uintptr_t)n;
    return call(SYS_WRITE, (uintptr_t)block);
}

void sh_close(int handle)
{
    uintptr_t block[1];
    block[0] = (uintptr_t)handle;
    (void)call(SYS_CLOSE, (uintptr_t)block);
}
