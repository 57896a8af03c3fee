//! TCA9548A 1-to-8 I2C switch (TI SCPS207): one 8-bit control register, no register
//! address. A write sets it (the last byte of a multi-byte write wins), a read returns it
//! (datasheet 8.6.1). Bit n connects channel n; 0 (power-on) connects none.

/// One multiplexer at `address` (0x70..=0x77).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tca9548aModel {
    pub address: u8,
    control: u8,
}

impl Tca9548aModel {
    pub fn new(address: u8) -> Self {
        Self {
            address,
            control: 0,
        }
    }

    /// Bit n set: channel n is connected.
    pub fn control(&self) -> u8 {
        self.control
    }

    /// A write of `bytes` (without the address byte).
    pub fn write(&mut self, bytes: &[u8]) {
        if let Some(&last) = bytes.last() {
            self.control = last;
        }
    }

    /// A read: every byte returns the control register.
    pub fn read(&self, buf: &mut [u8]) {
        buf.fill(self.control);
    }

    /// Power-on reset (or the RESET pin).
    pub fn reset(&mut self) {
        self.control = 0;
    }
}
