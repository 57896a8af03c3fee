//! Transmit ring between the scheduler (whole frames in) and USB CDC (any number of bytes
//! out per poll). Whole frames or nothing: `FrameSink::send` refuses a frame that does not
//! fit, so a slow host costs counted samples, never half frames.

use telearm_firmware::FrameSink;

/// 4 KB: 120 sample frames, 150 ms of 8 sensors at 100 Hz; rides out a host that reads in
/// bursts (USB full speed moves 64-byte packets every 1 ms frame).
const CAPACITY: usize = 4096;

pub struct TxRing {
    buf: [u8; CAPACITY],
    /// Index of the oldest byte.
    head: usize,
    /// Bytes queued.
    len: usize,
}

impl TxRing {
    pub const fn new() -> Self {
        TxRing {
            buf: [0; CAPACITY],
            head: 0,
            len: 0,
        }
    }

    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
    }

    /// Queues all of `bytes`, or nothing if they do not fit.
    pub fn push_bytes(&mut self, bytes: &[u8]) -> bool {
        if bytes.len() > CAPACITY - self.len {
            return false;
        }
        let mut at = (self.head + self.len) % CAPACITY;
        for &b in bytes {
            if let Some(slot) = self.buf.get_mut(at) {
                *slot = b;
            }
            at = (at + 1) % CAPACITY;
        }
        self.len += bytes.len();
        true
    }

    /// Offers the oldest contiguous run to `write`, which returns how many bytes it took;
    /// repeats while it takes everything offered.
    pub fn drain(&mut self, mut write: impl FnMut(&[u8]) -> usize) {
        while self.len > 0 {
            let run = self.len.min(CAPACITY - self.head);
            let Some(chunk) = self.buf.get(self.head..self.head + run) else {
                return;
            };
            let taken = write(chunk).min(run);
            self.head = (self.head + taken) % CAPACITY;
            self.len -= taken;
            if taken < run {
                return;
            }
        }
    }
}

impl FrameSink for TxRing {
    fn send(&mut self, frame: &[u8]) -> bool {
        self.push_bytes(frame)
    }
}
