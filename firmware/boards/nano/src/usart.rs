//! USART0 transmitter at 500000 baud, 8N1, interrupt-driven from a ring buffer, as the
//! scheduler's `FrameSink` (whole frames or nothing, never blocking).
//!
//! ATmega328P datasheet section 19 "USART0": in double-speed mode (U2X0 = 1)
//! baud = F_CPU / (8 * (UBRR0 + 1)) (table 19-1), so UBRR0 = 3 gives exactly
//! 16 MHz / 32 = 500000 baud, 0.0 % error (table 19-12). TX = PD1 (the Nano's TX pin, wired
//! to its USB-serial chip).

use core::cell::RefCell;

use avr_device::atmega328p::USART0;
use avr_device::interrupt::{self, Mutex};
use telearm_firmware::FrameSink;

const UBRR_500K_U2X: u16 = 3;
const U2X0: u8 = 1 << 1;
const TXEN0: u8 = 1 << 3;
const UDRIE0: u8 = 1 << 5;
const UCSZ_8BIT: u8 = 0b11 << 1; // UCSZ01:0 = 3 -> 8 data bits, 1 stop, no parity

/// 256 bytes: seven sample frames. At 8 sensors x 100 Hz the link drains a 34-byte frame
/// in 680 us while frames come every 1250 us, so the ring only fills when the UART is
/// oversubscribed (then samples are dropped and counted by the scheduler).
const CAPACITY: usize = 256;

struct Ring {
    buf: [u8; CAPACITY],
    head: u8,
    len: u16,
}

static TX: Mutex<RefCell<Ring>> = Mutex::new(RefCell::new(Ring {
    buf: [0; CAPACITY],
    head: 0,
    len: 0,
}));

/// Sets up USART0; frames queued with [`UartSink`] go out once interrupts are enabled.
pub fn init(usart: &USART0) {
    usart.ubrr0().write(|w| w.set(UBRR_500K_U2X));
    // SAFETY: documented bit patterns of UCSR0A/B/C (19.10).
    usart.ucsr0a().write(|w| unsafe { w.bits(U2X0) });
    usart.ucsr0c().write(|w| unsafe { w.bits(UCSZ_8BIT) });
    usart.ucsr0b().write(|w| unsafe { w.bits(TXEN0) });
}

fn enable_udre_interrupt(enable: bool) {
    // SAFETY: USART0 is only touched here (with interrupts off) and in the UDRE handler;
    // a read-modify-write of UCSR0B under a critical section does not race.
    let usart = unsafe { avr_device::atmega328p::Peripherals::steal() }.USART0;
    let bits = usart.ucsr0b().read().bits();
    let bits = if enable {
        bits | UDRIE0
    } else {
        bits & !UDRIE0
    };
    usart.ucsr0b().write(|w| unsafe { w.bits(bits) });
}

/// The scheduler's sink: queues a whole frame or refuses it.
pub struct UartSink;

impl UartSink {
    pub fn queue(&mut self, bytes: &[u8]) -> bool {
        interrupt::free(|cs| {
            let mut ring = TX.borrow(cs).borrow_mut();
            let len = usize::from(ring.len);
            if bytes.len() > CAPACITY - len {
                return false;
            }
            let mut at = (usize::from(ring.head) + len) % CAPACITY;
            for &b in bytes {
                if let Some(slot) = ring.buf.get_mut(at) {
                    *slot = b;
                }
                at = (at + 1) % CAPACITY;
            }
            ring.len += bytes.len() as u16;
            enable_udre_interrupt(true);
            true
        })
    }
}

impl FrameSink for UartSink {
    fn send(&mut self, frame: &[u8]) -> bool {
        self.queue(frame)
    }
}

// USART data register empty: move the next byte, or stop the interrupt when drained.
#[avr_device::interrupt(atmega328p)]
fn USART_UDRE() {
    interrupt::free(|cs| {
        let mut ring = TX.borrow(cs).borrow_mut();
        if ring.len == 0 {
            enable_udre_interrupt(false);
            return;
        }
        let byte = ring.buf.get(usize::from(ring.head)).copied().unwrap_or(0);
        // SAFETY: writing UDR0 is the USART's transmit path; only this handler does it.
        let usart = unsafe { avr_device::atmega328p::Peripherals::steal() }.USART0;
        usart.udr0().write(|w| w.set(byte));
        ring.head = ring.head.wrapping_add(1); // CAPACITY = 256: u8 wraps with the ring
        ring.len -= 1;
    });
}
