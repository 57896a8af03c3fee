//! The board's device id: the 64-bit unique ID of the Pico's QSPI flash.
//!
//! The RP2040 itself has no unique ID (RP2040 datasheet: all dies are identical), so the
//! Pico SDK's `pico_unique_id` uses the flash's: Winbond W25Q16JV datasheet 8.2.40 "Read
//! Unique ID Number (4Bh)": command 0x4B, four dummy bytes, then the 64-bit ID, most
//! significant byte first. It is set at the flash factory and survives reflashing, so the
//! agent's per-sensor calibration files (keyed by it) follow the physical board.
//!
//! Reading it means leaving execute-in-place: the routine that talks to the flash runs
//! from RAM, calls only boot-ROM functions through pointers fetched beforehand, and uses
//! raw volatile register accesses (no call into flash-resident code). XIP is restored
//! afterwards by re-running a RAM copy of the second-stage bootloader (as the SDK's
//! `flash_enable_xip_via_boot2` does), so code keeps running at full QSPI speed.
//!
//! Register addresses: RP2040 datasheet 4.10 (SSI at 0x1800_0000: SR 0x28, DR0 0x60) and
//! 2.19.6.3 (IO_QSPI at 0x4001_8000: GPIO_QSPI_SS_CTRL 0x0C, OUTOVER bits 9:8,
//! 2 = drive low, 3 = drive high).

use rp2040_hal::rom_data;

const SSI_SR: *const u32 = 0x1800_0028 as *const u32;
const SSI_DR0: *mut u32 = 0x1800_0060 as *mut u32;
const QSPI_SS_CTRL: *mut u32 = 0x4001_800C as *mut u32;
const SR_TFNF: u32 = 1 << 1; // transmit FIFO not full
const SR_RFNE: u32 = 1 << 3; // receive FIFO not empty
const OUTOVER_MASK: u32 = 0b11 << 8;
const OUTOVER_LOW: u32 = 0b10 << 8;
const OUTOVER_HIGH: u32 = 0b11 << 8;
/// SSI FIFOs are 16 deep; keep fewer bytes in flight so the RX FIFO never overflows.
const MAX_IN_FLIGHT: usize = 14;
/// 0x4B, 4 dummy bytes, 8 ID bytes.
const CMD_LEN: usize = 13;

#[repr(C)]
struct RomFns {
    connect_internal_flash: unsafe extern "C" fn(),
    flash_exit_xip: unsafe extern "C" fn(),
    flash_flush_cache: unsafe extern "C" fn(),
    enter_xip: unsafe extern "C" fn(),
}

/// Reads the flash unique ID. Must run before core 1 or DMA touch flash; interrupts are
/// disabled for the ~20 us it takes.
pub fn flash_unique_id() -> u64 {
    // The second-stage bootloader, copied to RAM while XIP still works; called as a plain
    // function it re-enables fast XIP and returns (it only jumps to the vector table when
    // entered from the boot ROM with lr = 0).
    let mut boot2 = [0u32; 64];
    // SAFETY: 0x1000_0000 is the start of XIP flash, 256 readable bytes (the BOOT2 image);
    // `boot2` is 256 bytes of RAM; the regions do not overlap.
    unsafe {
        core::ptr::copy_nonoverlapping(0x1000_0000 as *const u32, boot2.as_mut_ptr(), 64);
    }
    // SAFETY: a Thumb function pointer into RAM holding the boot2 code (bit 0 set).
    let enter_xip: unsafe extern "C" fn() =
        unsafe { core::mem::transmute((boot2.as_ptr() as usize) | 1) };
    let rom = RomFns {
        connect_internal_flash: rom_data::connect_internal_flash::ptr(),
        flash_exit_xip: rom_data::flash_exit_xip::ptr(),
        flash_flush_cache: rom_data::flash_flush_cache::ptr(),
        enter_xip,
    };
    let mut buf = [0u8; CMD_LEN];
    buf[0] = 0x4B;
    cortex_m::interrupt::free(|_| {
        // SAFETY: interrupts are off, core 1 is parked and no DMA runs, so nothing fetches
        // from flash while XIP is down; `buf` is CMD_LEN bytes.
        unsafe { flash_cmd_from_ram(&rom, buf.as_mut_ptr(), CMD_LEN) }
    });
    let mut id = [0u8; 8];
    id.copy_from_slice(&buf[5..]);
    u64::from_be_bytes(id)
}

/// Full-duplex SPI transfer of `len` bytes in place through the SSI with chip select
/// forced low. Runs from RAM (`.data` is copied to RAM by cortex-m-rt).
#[inline(never)]
#[unsafe(link_section = ".data.ram_func")]
unsafe fn flash_cmd_from_ram(rom: &RomFns, buf: *mut u8, len: usize) {
    // SAFETY (whole body): the caller guarantees exclusive access to the flash and SSI;
    // all addresses are the fixed RP2040 registers above and `buf[..len]`.
    unsafe {
        (rom.connect_internal_flash)();
        (rom.flash_exit_xip)();
        QSPI_SS_CTRL.write_volatile((QSPI_SS_CTRL.read_volatile() & !OUTOVER_MASK) | OUTOVER_LOW);
        let (mut sent, mut received) = (0usize, 0usize);
        while received < len {
            let status = SSI_SR.read_volatile();
            if sent < len && status & SR_TFNF != 0 && sent - received < MAX_IN_FLIGHT {
                SSI_DR0.write_volatile(u32::from(buf.add(sent).read_volatile()));
                sent += 1;
            }
            if status & SR_RFNE != 0 {
                buf.add(received)
                    .write_volatile(SSI_DR0.read_volatile() as u8);
                received += 1;
            }
        }
        QSPI_SS_CTRL.write_volatile((QSPI_SS_CTRL.read_volatile() & !OUTOVER_MASK) | OUTOVER_HIGH);
        // Flushes the XIP cache and releases the chip-select override (boot ROM 2.8.3.1.3).
        (rom.flash_flush_cache)();
        (rom.enter_xip)();
    }
}
