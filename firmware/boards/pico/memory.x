/* Raspberry Pi Pico: RP2040 with 2 MB of QSPI flash (W25Q16JV). The first 256 bytes of
   flash hold the second-stage bootloader (BOOT2) that sets up execute-in-place. */
MEMORY {
    BOOT2 : ORIGIN = 0x10000000, LENGTH = 0x100
    FLASH : ORIGIN = 0x10000100, LENGTH = 2048K - 0x100
    RAM   : ORIGIN = 0x20000000, LENGTH = 256K
}

EXTERN(BOOT2_FIRMWARE)

SECTIONS {
    /* BOOT2 must be the first 256 bytes of the image. */
    .boot2 ORIGIN(BOOT2) :
    {
        KEEP(*(.boot2));
    } > BOOT2
} INSERT BEFORE .text;
