/*
 * Runs the Nano firmware ELF in simavr (ATmega328P, 16 MHz) for a given simulated time
 * and writes every byte the USART0 transmitter sends to stdout, raw. Used by
 * firmware/boards/build.sh as a boot smoke test: with no I2C device on the simulated bus
 * the firmware must still come up and send decodable hello and status frames.
 *
 *   uart_capture FIRMWARE.elf SECONDS OUT.bin
 *
 * (The bytes go to a file: simavr's ELF loader prints its own messages on stdout.)
 */
#include <stdio.h>
#include <stdlib.h>
#include <stdint.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/avr_uart.h>

#define PAINT 0xA5

static void on_uart_byte(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	fputc((int)(value & 0xFF), (FILE *)param);
}

int main(int argc, char **argv)
{
	if (argc != 4) {
		fprintf(stderr, "usage: %s FIRMWARE.elf SECONDS OUT.bin\n", argv[0]);
		return 2;
	}
	FILE *out = fopen(argv[3], "wb");
	if (!out) {
		fprintf(stderr, "uart_capture: cannot create %s\n", argv[3]);
		return 1;
	}
	elf_firmware_t fw = {0};
	if (elf_read_firmware(argv[1], &fw) != 0) {
		fprintf(stderr, "uart_capture: cannot read %s\n", argv[1]);
		return 1;
	}
	avr_t *avr = avr_make_mcu_by_name("atmega328p");
	if (!avr) {
		fprintf(stderr, "uart_capture: simavr has no atmega328p core\n");
		return 1;
	}
	avr_init(avr);
	avr->frequency = 16000000;
	avr_load_firmware(avr, &fw);
	avr->log = LOG_NONE;
	/* Paint the SRAM so the stack's high-water mark can be found afterwards. */
	for (uint32_t a = 0x100; a <= avr->ramend; a++)
		avr->data[a] = PAINT;

	/* Raw bytes to our callback, not simavr's line-buffered console printing. */
	uint32_t flags = 0;
	avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
	flags &= ~AVR_UART_FLAG_STDIO;
	avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
				on_uart_byte, out);

	double seconds = atof(argv[2]);
	avr_cycle_count_t end = (avr_cycle_count_t)(seconds * 16000000.0);
	while (avr->cycle < end) {
		int state = avr_run(avr);
		if (state == cpu_Done || state == cpu_Crashed) {
			fprintf(stderr, "uart_capture: cpu stopped (state %d) at cycle %llu\n", state,
				(unsigned long long)avr->cycle);
			return 1;
		}
	}
	/* Lowest stack address: scanning down from RAMEND, the first run of 32 painted bytes. */
	uint32_t low = avr->ramend, run = 0;
	for (uint32_t a = avr->ramend; a >= 0x100 && run < 32; a--) {
		run = (avr->data[a] == PAINT) ? run + 1 : 0;
		low = a;
	}
	fprintf(stderr, "uart_capture: stack high-water mark %u bytes below RAMEND\n",
		avr->ramend - (low + run) + 1);
	if (fclose(out) != 0) {
		fprintf(stderr, "uart_capture: cannot write %s\n", argv[3]);
		return 1;
	}
	return 0;
}
