//! Size probe (not part of the workspace): the firmware core with a 4-sensor table built
//! for the ATmega328P, with a stand-in bus, clock and sink whose results the optimiser
//! cannot predict. `SCHED_SIZES` holds size_of the scheduler for 4, 8 and 64 sensors.
//! Build and read it as shown in firmware/README.md ("Memory").
#![no_std]
#![no_main]

use core::hint::black_box;
use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, Operation};
use telearm_firmware::{BoardKind, Config, FrameSink, MicrosClock, Scheduler, frame_buffer_len};

struct Bus;
impl ErrorType for Bus {
    type Error = ErrorKind;
}
impl I2c for Bus {
    fn transaction(&mut self, address: u8, ops: &mut [Operation<'_>]) -> Result<(), ErrorKind> {
        for op in ops {
            match op {
                Operation::Write(w) => {
                    black_box((address, w.len(), w.first().copied()));
                }
                Operation::Read(r) => {
                    for b in r.iter_mut() {
                        *b = black_box(0u8);
                    }
                }
            }
        }
        if black_box(false) {
            Err(ErrorKind::Other)
        } else {
            Ok(())
        }
    }
}
struct Clock;
impl MicrosClock for Clock {
    fn now_us(&mut self) -> u32 {
        black_box(0)
    }
}
struct Sink;
impl FrameSink for Sink {
    fn send(&mut self, f: &[u8]) -> bool {
        black_box(f.len()) > 0
    }
}

type Nano4 = Scheduler<Bus, Clock, 4, { frame_buffer_len(4) }>;
type Nano8 = Scheduler<Bus, Clock, 8, { frame_buffer_len(8) }>;
type Full64 = Scheduler<Bus, Clock, 64>;
#[used]
#[unsafe(no_mangle)]
static SCHED_SIZES: [u16; 3] = [
    core::mem::size_of::<Nano4>() as u16,
    core::mem::size_of::<Nano8>() as u16,
    core::mem::size_of::<Full64>() as u16,
];

#[unsafe(no_mangle)]
pub extern "C" fn main() -> ! {
    black_box(&SCHED_SIZES);
    let config = Config::new(BoardKind::Nano, 1);
    let mut s: Scheduler<Bus, Clock, 4, { frame_buffer_len(4) }> =
        match Scheduler::new(Bus, Clock, config) {
            Ok(s) => s,
            Err(_) => loop {},
        };
    loop {
        black_box(s.poll(&mut Sink));
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    loop {}
}
