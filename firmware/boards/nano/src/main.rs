//! telearm firmware for the Arduino Nano (ATmega328P, 16 MHz).
//!
//! Glue only: the sampling logic is `telearm_firmware::Scheduler`. This file wires
//! - the TWI (I2C) at 400 kHz on A4 (SDA) / A5 (SCL), internal pull-ups on ([`twi`]);
//! - USART0 at 500000 baud 8N1 through the Nano's USB-serial chip ([`usart`]);
//! - Timer1 as the microsecond clock ([`clock`]);
//! - device_id from EEPROM ([`device_id`]);
//! - the LED on D13: steady on while at least one sensor is sampled, blinking 2 Hz while
//!   none is.
//!
//! Up to 8 sensors (the link budget: 8 x 100 Hz = 54.6 % of 500 kbaud, see
//! docs/serial-protocol.md); the scheduler with its 83-byte hello buffer takes ~310 bytes
//! of the 2 KB SRAM.
#![no_std]
#![no_main]
#![feature(abi_avr_interrupt, asm_experimental_arch)]

mod clock;
mod device_id;
mod twi;
mod usart;

use avr_device::atmega328p::Peripherals;
use telearm_firmware::{BoardKind, Config, MicrosClock, Scheduler, frame_buffer_len};

/// Sensors this board samples at most (the 2 KB SRAM and the UART budget).
const MAX_SENSORS: usize = 8;

const PB5_LED: u8 = 1 << 5;
const PC4_SDA: u8 = 1 << 4;
const PC5_SCL: u8 = 1 << 5;

#[avr_device::entry]
fn main() -> ! {
    let Some(dp) = Peripherals::take() else {
        halt()
    };

    // SAFETY: documented bit patterns of the port registers (13.4): D13 = PB5 output;
    // pull-ups on the TWI pins (the TWI overrides their direction when enabled).
    dp.PORTB.ddrb().write(|w| unsafe { w.bits(PB5_LED) });
    dp.PORTC
        .portc()
        .write(|w| unsafe { w.bits(PC4_SDA | PC5_SCL) });

    let mut clock = clock::Timer1Clock::new(dp.TC1);
    usart::init(&dp.USART0);
    // SAFETY: the handlers (USART_UDRE, TIMER1_OVF) only touch state behind Mutexes.
    unsafe { avr_device::interrupt::enable() };

    // The scheduler's first frame is a lone 0x00, so a frame cut by a reset is not glued
    // to the first new one.
    let mut sink = usart::UartSink;

    let id = device_id::device_id(&dp.EEPROM, &dp.ADC, || clock.now_us() as u16);
    let i2c = twi::Twi::new(dp.TWI);
    let config = Config::new(BoardKind::Nano, id);
    let Ok(mut scheduler) =
        Scheduler::<_, _, MAX_SENSORS, { frame_buffer_len(MAX_SENSORS) }>::new(i2c, clock, config)
    else {
        halt()
    };

    let portb = dp.PORTB;
    loop {
        scheduler.poll(&mut sink);
        let blink_on = (scheduler.clock_mut().now_us() >> 18) & 1 == 0; // 262 ms period halves
        let on = scheduler.present_mask() != 0 || blink_on;
        // SAFETY: PORTB bit 5 drives the LED; the other PORTB bits are unused inputs.
        portb
            .portb()
            .write(|w| unsafe { w.bits(if on { PB5_LED } else { 0 }) });
    }
}

/// A start-up failure with no way to report it: the LED stays dark and nothing is sent.
fn halt() -> ! {
    loop {
        avr_device::asm::sleep();
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    avr_device::interrupt::disable();
    halt()
}
