//! The board's device id: 8 bytes at EEPROM address 0 (little-endian).
//!
//! The ATmega328P has no unique serial number, so the id lives in EEPROM, which survives
//! reflashing through the Arduino bootloader (only an ISP chip erase without the EESAVE
//! fuse clears it). A technician may program a chosen id with avrdude (README); an erased
//! EEPROM (all 0xFF, as shipped) gets an id made at first boot from ADC noise of the
//! internal temperature sensor and timer jitter, written once and kept.
//! ATmega328P datasheet section 8.6 (EEPROM access: EEAR, EEDR, EECR, EEMPE then EEPE
//! within four cycles) and 24.8 (temperature sensor: ADMUX MUX = 0b1000, 1.1 V reference).

use avr_device::atmega328p::{ADC, EEPROM};

const EERE: u8 = 1 << 0;
const EEPE: u8 = 1 << 1;
const ID_ADDR: u16 = 0;

fn wait_ready(eeprom: &EEPROM) {
    while eeprom.eecr().read().bits() & EEPE != 0 {}
}

fn read_byte(eeprom: &EEPROM, addr: u16) -> u8 {
    wait_ready(eeprom);
    eeprom.eear().write(|w| w.set(addr));
    // SAFETY: EERE starts a read (8.6.3).
    eeprom.eecr().write(|w| unsafe { w.bits(EERE) });
    eeprom.eedr().read().bits()
}

fn write_byte(eeprom: &EEPROM, addr: u16, value: u8) {
    wait_ready(eeprom);
    eeprom.eear().write(|w| w.set(addr));
    eeprom.eedr().write(|w| w.set(value));
    avr_device::interrupt::free(|_| {
        // SAFETY: EECR is I/O address 0x1F; `sbi` sets EEMPE (bit 2) then EEPE (bit 1) in
        // consecutive 2-cycle instructions, inside the 4-cycle window the datasheet
        // requires (8.6.3), with interrupts off.
        unsafe { core::arch::asm!("sbi 0x1f, 2", "sbi 0x1f, 1") };
    });
}

/// Mixes 64 conversions of the temperature sensor (their low bits are noise) and the
/// Timer1 count at each (conversion time jitters) into 64 bits (SplitMix64 finaliser).
fn fresh_id(adc: &ADC, timer_ticks: &mut impl FnMut() -> u16) -> u64 {
    const ADEN: u8 = 1 << 7;
    const ADSC: u8 = 1 << 6;
    const PRESCALER_128: u8 = 0b111;
    // SAFETY: documented bit patterns of ADMUX (REFS = 0b11 internal 1.1 V, MUX = 0b1000
    // temperature sensor) and ADCSRA (24.9).
    adc.admux().write(|w| unsafe { w.bits(0b1100_1000) });
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    for _ in 0..64 {
        adc.adcsra()
            .write(|w| unsafe { w.bits(ADEN | ADSC | PRESCALER_128) });
        while adc.adcsra().read().bits() & ADSC != 0 {}
        let sample = u64::from(adc.adc().read().bits()) ^ (u64::from(timer_ticks()) << 16);
        state = (state ^ sample).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        state ^= state >> 31;
    }
    adc.adcsra().write(|w| unsafe { w.bits(0) }); // ADC off again (saves ~0.3 mA)
    state
}

/// Reads the id, creating and storing one if the EEPROM is erased.
pub fn device_id(eeprom: &EEPROM, adc: &ADC, mut timer_ticks: impl FnMut() -> u16) -> u64 {
    let mut bytes = [0u8; 8];
    for (i, b) in bytes.iter_mut().enumerate() {
        *b = read_byte(eeprom, ID_ADDR + i as u16);
    }
    let id = u64::from_le_bytes(bytes);
    if id != u64::MAX && id != 0 {
        return id;
    }
    let id = fresh_id(adc, &mut timer_ticks);
    for (i, b) in id.to_le_bytes().iter().enumerate() {
        write_byte(eeprom, ID_ADDR + i as u16, *b);
    }
    id
}
