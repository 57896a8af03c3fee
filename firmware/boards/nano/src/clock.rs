//! Microsecond clock from Timer1: 16 MHz / 8 = 2 MHz (0.5 us per tick), overflow every
//! 32.768 ms counted in an interrupt. ATmega328P datasheet section 15 "16-bit
//! Timer/Counter1": normal mode (WGM = 0), CS1 = 0b010 (clk/8, table 15-6), TOIE1.
//!
//! now_us = (overflows * 65536 + TCNT1) / 2 = overflows << 15 | TCNT1 >> 1, computed in u32
//! so it wraps at 2^32 us (71.6 min) as `MicrosClock` requires.

use core::cell::Cell;

use avr_device::atmega328p::TC1;
use avr_device::interrupt::{self, Mutex};
use telearm_firmware::MicrosClock;

const CS1_CLK_DIV_8: u8 = 0b010;
const TOIE1: u8 = 1 << 0;
const TOV1: u8 = 1 << 0;

static OVERFLOWS: Mutex<Cell<u32>> = Mutex::new(Cell::new(0));

pub struct Timer1Clock {
    tc1: TC1,
}

impl Timer1Clock {
    pub fn new(tc1: TC1) -> Self {
        // SAFETY: documented bit patterns of TCCR1A/B and TIMSK1 (15.11).
        tc1.tccr1a().write(|w| unsafe { w.bits(0) });
        tc1.tccr1b().write(|w| unsafe { w.bits(CS1_CLK_DIV_8) });
        tc1.timsk1().write(|w| unsafe { w.bits(TOIE1) });
        Timer1Clock { tc1 }
    }
}

impl MicrosClock for Timer1Clock {
    fn now_us(&mut self) -> u32 {
        interrupt::free(|cs| {
            let mut overflows = OVERFLOWS.borrow(cs).get();
            let ticks = self.tc1.tcnt1().read().bits();
            // An overflow that happened after interrupts went off is still pending: count
            // it if the counter value read is from after the wrap.
            if self.tc1.tifr1().read().bits() & TOV1 != 0 && ticks < 0x8000 {
                overflows = overflows.wrapping_add(1);
            }
            (overflows << 15) | u32::from(ticks >> 1)
        })
    }
}

#[avr_device::interrupt(atmega328p)]
fn TIMER1_OVF() {
    interrupt::free(|cs| {
        let c = OVERFLOWS.borrow(cs);
        c.set(c.get().wrapping_add(1));
    });
}
