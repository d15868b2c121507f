/*
 * semihost.h - ARM semihosting (BKPT 0xAB): the QEMU board's debug channel to the host, used
 * for its provisioning (the command line), its log, the replay's files and the exit status.
 * On hardware it needs a debug probe that serves semihosting (OpenOCD: `arm semihosting
 * enable`); without one the BKPT faults, so a production image does not call these.
 */
#ifndef SEMIHOST_H
#define SEMIHOST_H

#include <stddef.h>
#include <stdint.h>

/* Print a NUL-terminated string on the host (QEMU: its stderr). */
void sh_write0(const char *text);
/* Print an unsigned number in decimal. */
void sh_write_u32(uint32_t value);
/* End the emulation: status 0 (success) or 1 (any other value). */
void sh_exit(int status);
/* The command line (QEMU: the image's path, then -append's words) into buf; its length, or -1. */
int sh_cmdline(char *buf, size_t cap);
/* Open a host file: mode 1 "rb", 5 "wb". A handle, or -1. */
int sh_open(const char *path, int mode);
/* Read up to n bytes; the number read (0 at the end), or -1. */
int sh_read(int handle, void *buf, size_t n);
/* Write n bytes; 0 on success. */
int sh_write(int handle, const void *buf, size_t n);
void sh_close(int handle);

#endif /* SEMIHOST_H */
