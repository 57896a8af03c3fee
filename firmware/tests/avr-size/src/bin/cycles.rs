//! CPU cost of the firmware core on an ATmega328P, run in simavr (see firmware/README.md,
//! "Timing budget"): 4 sensors behind one multiplexer on an instant stand-in bus, virtual
//! time jumped to each returned deadline, and Timer1 (16 MHz, no prescaler) around every
//! `poll`. Prints, over the UART, the cycles of the polls that produced a sample frame.
#![no_std]
#![no_main]

use core::cell::Cell;
use core::ptr::{read_volatile, write_volatile};

use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, NoAcknowledgeSource, Operation};
use telearm_firmware::{BoardKind, Config, FrameSink, MicrosClock, Scheduler, frame_buffer_len};

// ATmega328P data-space addresses (datasheet, register summary).
const UCSR0A: *mut u8 = 0xC0 as *mut u8;
const UCSR0B: *mut u8 = 0xC1 as *mut u8;
const UDR0: *mut u8 = 0xC6 as *mut u8;
const TCCR1B: *mut u8 = 0x81 as *mut u8;
const TCNT1L: *mut u8 = 0x84 as *mut u8;
const TCNT1H: *mut u8 = 0x85 as *mut u8;

fn putc(c: u8) {
    // SAFETY: memory-mapped UART registers of the ATmega328P.
    unsafe {
        while read_volatile(UCSR0A) & (1 << 5) == 0 {}
        write_volatile(UDR0, c);
    }
}

fn put_str(s: &str) {
    for b in s.bytes() {
        putc(b);
    }
}

fn put_u32(mut v: u32) {
    let mut digits = [0u8; 10];
    let mut n = 0;
    loop {
        digits[n] = b'0' + (v % 10) as u8;
        n += 1;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    while n > 0 {
        n -= 1;
        putc(digits[n]);
    }
}

fn timer1() -> u16 {
    // SAFETY: Timer1 counter registers; the low byte must be read first (datasheet 15.3).
    unsafe {
        let lo = read_volatile(TCNT1L);
        let hi = read_volatile(TCNT1H);
        u16::from_le_bytes([lo, hi])
    }
}

/// One TCA9548A at 0x70, MPU-9250s at 0x68 on channels 0..=3, AK8963 always ready.
struct Bus {
    control: u8,
}

impl ErrorType for Bus {
    type Error = ErrorKind;
}

impl I2c for Bus {
    fn transaction(&mut self, address: u8, ops: &mut [Operation<'_>]) -> Result<(), ErrorKind> {
        let present = match address {
            0x70 => true,
            0x68 | 0x0C => self.control & 0x0F != 0,
            _ => false,
        };
        if !present {
            return Err(ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address));
        }
        let mut reg = 0u8;
        for op in ops {
            match op {
                Operation::Write(w) => {
                    if address == 0x70 {
                        self.control = w.first().copied().unwrap_or(0);
                    }
                    reg = w.first().copied().unwrap_or(0);
                }
                Operation::Read(r) => {
                    for (i, b) in r.iter_mut().enumerate() {
                        *b = match (address, reg, i) {
                            (0x68, 0x75, 0) => 0x71,
                            (0x0C, 0x00, 0) => 0x48,
                            (0x0C, 0x02, 0) => 0x01,
                            (_, _, i) => i as u8 * 17,
                        };
                    }
                }
            }
        }
        Ok(())
    }
}

struct Clock<'a>(&'a Cell<u32>);

impl MicrosClock for Clock<'_> {
    fn now_us(&mut self) -> u32 {
        self.0.get()
    }
}

struct Sink {
    samples: u32,
}

impl FrameSink for Sink {
    fn send(&mut self, frame: &[u8]) -> bool {
        // Sample frames are the 34-byte ones.
        if frame.len() == 34 {
            self.samples += 1;
        }
        true
    }
}

#[unsafe(no_mangle)]
pub extern "C" fn main() -> ! {
    // SAFETY: enable the UART transmitter and start Timer1 at clk/1.
    unsafe {
        write_volatile(UCSR0B, 1 << 3);
        write_volatile(TCCR1B, 1);
    }
    // The protocol encoder alone, for comparison.
    let mut buf = [0u8; 40];
    let sample = telearm_protocol::Sample {
        seq: core::hint::black_box(123_456),
        t_us: core::hint::black_box(987_654_321),
        sensor_index: 2,
        gyro: [-12, 345, -6789],
        accel: [1, -2048, 30_000],
        mag: [-300, 150, 45],
        flags: 1,
    };
    let t0 = timer1();
    let len = telearm_protocol::encode_sample(core::hint::black_box(&sample), &mut buf);
    let encode_cycles = timer1().wrapping_sub(t0);
    core::hint::black_box((len.is_ok(), &buf));
    put_str("encode_sample cycles ");
    put_u32(u32::from(encode_cycles));
    put_str("\n");
    let time = Cell::new(0u32);
    let config = Config::new(BoardKind::Nano, 1);
    let Ok(mut s) = Scheduler::<Bus, Clock, 4, { frame_buffer_len(4) }>::new(
        Bus { control: 0 },
        Clock(&time),
        config,
    ) else {
        loop {}
    };
    let mut sink = Sink { samples: 0 };
    let (mut count, mut sum, mut max) = (0u32, 0u32, 0u16);
    while count < 400 {
        let before = sink.samples;
        let t0 = timer1();
        let due = s.poll(&mut sink);
        let cycles = timer1().wrapping_sub(t0);
        if sink.samples != before && time.get() > 300_000 {
            count += 1;
            sum += u32::from(cycles);
            max = max.max(cycles);
        }
        if (due.wrapping_sub(time.get()) as i32) > 0 {
            time.set(due);
        }
    }
    put_str("sample polls ");
    put_u32(count);
    put_str(" avg_cycles ");
    put_u32(sum / count);
    put_str(" max_cycles ");
    put_u32(u32::from(max));
    put_str("\n");
    loop {}
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    loop {}
}
