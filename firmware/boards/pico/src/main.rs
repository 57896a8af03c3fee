//! telearm firmware for the Raspberry Pi Pico (RP2040).
//!
//! Glue only: the sampling logic is `telearm_firmware::Scheduler`. This file wires
//! - I2C0 at 400 kHz on GP4 (SDA) / GP5 (SCL), internal pull-ups on (the MPU-9250 and
//!   TCA9548A breakout boards carry their own 4.7-10 kOhm pull-ups as well);
//! - the 1 MHz hardware timer (TIMERAWL) as the scheduler's microsecond clock;
//! - USB CDC (usb-device + usbd-serial), VID:PID 2E8A:000A (the Pico SDK's CDC id, which
//!   the agent's port detection looks for), serial-number string = device id in hex;
//! - device_id = the 64-bit unique ID of the on-board QSPI flash (see [`flash_unique_id`]);
//! - the LED on GP25: steady on while at least one sensor is sampled, blinking 2 Hz while
//!   none is (nothing plugged in, or wiring fault).
#![no_std]
#![no_main]

mod flash_id;
mod tx_ring;

use panic_halt as _;
use rp2040_hal as hal;

use embedded_hal::digital::OutputPin;
use hal::{
    fugit::RateExtU32,
    gpio::{FunctionI2C, Pin, PullUp},
    pac,
    usb::UsbBus,
};
use telearm_firmware::{BoardKind, Config, MicrosClock, Scheduler};
use usb_device::{class_prelude::UsbBusAllocator, prelude::*};
use usbd_serial::SerialPort;

use crate::tx_ring::TxRing;

/// Second-stage bootloader for the Pico's W25Q16JV flash (the W25Q080 loader fits the
/// whole W25Qxx family); must be the first 256 bytes of flash (memory.x).
#[unsafe(link_section = ".boot2")]
#[used]
pub static BOOT2: [u8; 256] = rp2040_boot2::BOOT_LOADER_W25Q080;

/// The Pico's crystal.
const XTAL_FREQ_HZ: u32 = 12_000_000;

/// The RP2040 timer counts microseconds (clk_ref-derived 1 MHz tick, RP2040 datasheet
/// 4.6); its low word wraps every 71.6 min, as `MicrosClock` expects.
struct TimerClock(hal::Timer);

impl MicrosClock for TimerClock {
    fn now_us(&mut self) -> u32 {
        self.0.get_counter_low()
    }
}

/// Stops here on a start-up failure that leaves no way to report it (clock or peripheral
/// set-up): the LED stays dark and no USB device appears, which the README's
/// troubleshooting table names.
fn halt() -> ! {
    loop {
        cortex_m::asm::wfi();
    }
}

#[hal::entry]
fn main() -> ! {
    let Some(mut pac) = pac::Peripherals::take() else {
        halt()
    };
    let mut watchdog = hal::Watchdog::new(pac.WATCHDOG);
    let Ok(clocks) = hal::clocks::init_clocks_and_plls(
        XTAL_FREQ_HZ,
        pac.XOSC,
        pac.CLOCKS,
        pac.PLL_SYS,
        pac.PLL_USB,
        &mut pac.RESETS,
        &mut watchdog,
    ) else {
        halt()
    };

    // Before anything runs from flash concurrently (no DMA, core 1 idle).
    let device_id = flash_id::flash_unique_id();

    let sio = hal::Sio::new(pac.SIO);
    let pins = hal::gpio::Pins::new(
        pac.IO_BANK0,
        pac.PADS_BANK0,
        sio.gpio_bank0,
        &mut pac.RESETS,
    );
    let mut led = pins.gpio25.into_push_pull_output();
    let timer = hal::Timer::new(pac.TIMER, &mut pac.RESETS, &clocks);

    let sda: Pin<_, FunctionI2C, PullUp> = pins.gpio4.reconfigure();
    let scl: Pin<_, FunctionI2C, PullUp> = pins.gpio5.reconfigure();
    let i2c = hal::I2C::i2c0(
        pac.I2C0,
        sda,
        scl,
        400.kHz(),
        &mut pac.RESETS,
        hal::Clock::freq(&clocks.system_clock),
    );

    let usb_bus = UsbBusAllocator::new(UsbBus::new(
        pac.USBCTRL_REGS,
        pac.USBCTRL_DPRAM,
        clocks.usb_clock,
        true,
        &mut pac.RESETS,
    ));
    let mut serial = SerialPort::new(&usb_bus);
    let Some(serial_hex) = cortex_m::singleton!(: [u8; 16] = [0; 16]) else {
        halt()
    };
    let serial_str = hex_u64(device_id, serial_hex);
    let Ok(builder) = UsbDeviceBuilder::new(&usb_bus, UsbVidPid(0x2E8A, 0x000A)).strings(&[
        StringDescriptors::default()
            .manufacturer("telearm")
            .product("telearm sensor board (Pico)")
            .serial_number(serial_str),
    ]) else {
        halt()
    };
    let mut usb_dev = builder.device_class(usbd_serial::USB_CLASS_CDC).build();

    let config = Config::new(BoardKind::Pico, device_id);
    // 64 sensors (8 multiplexers x 8 channels) and the default 476-byte frame buffer:
    // about 1.7 KB of the 264 KB SRAM.
    let Ok(mut scheduler) = Scheduler::<_, _, 64>::new(i2c, TimerClock(timer), config) else {
        halt()
    };

    let mut tx = TxRing::new();

    loop {
        // usb-device must be polled at least every few ms; a scheduler poll does at most
        // three I2C transactions (< 1 ms at 400 kHz), so a plain loop is enough.
        usb_dev.poll(&mut [&mut serial]);
        let mut discard = [0u8; 64];
        let _ = serial.read(&mut discard); // the link is one-way; keep the OUT endpoint free

        if usb_dev.state() == UsbDeviceState::Configured {
            tx.drain(|chunk| serial.write(chunk).unwrap_or(0));
        } else {
            // No host: stale frames would only delay the fresh ones when it comes.
            tx.clear();
        }

        scheduler.poll(&mut tx);

        let now_us = timer.get_counter_low();
        let blink_on = (now_us >> 18) & 1 == 0; // 262 ms on, 262 ms off
        let on = scheduler.present_mask() != 0 || blink_on;
        let _ = if on { led.set_high() } else { led.set_low() };
    }
}

/// Lower-case hex of `value` (16 digits), for the USB serial-number string.
fn hex_u64(value: u64, out: &'static mut [u8; 16]) -> &'static str {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    for (i, slot) in out.iter_mut().enumerate() {
        let nibble = (value >> (60 - 4 * i)) & 0xF;
        *slot = DIGITS[nibble as usize];
    }
    core::str::from_utf8(out).unwrap_or("0")
}
