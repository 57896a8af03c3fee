//! Blocking TWI (I2C) master on the ATmega328P, implementing `embedded_hal::i2c::I2c`.
//!
//! ATmega328P datasheet (DS40002061B) section 22 "2-wire Serial Interface": bit rate
//! SCL = F_CPU / (16 + 2 * TWBR * prescaler) (22.5.2) gives TWBR = 12, prescaler 1 for
//! 400 kHz at 16 MHz; status codes of master transmitter / receiver mode are tables 22-3
//! and 22-4. Every wait for TWINT is bounded, so a stuck or missing bus gives an error
//! (the scheduler counts it and marks the sensor lost) instead of hanging the board.

use avr_device::atmega328p::TWI;
use embedded_hal::i2c::{self, ErrorKind, NoAcknowledgeSource, Operation, SevenBitAddress};

const F_CPU_HZ: u32 = 16_000_000;
const SCL_HZ: u32 = 400_000;
const TWBR_VALUE: u8 = ((F_CPU_HZ / SCL_HZ - 16) / 2) as u8; // = 12

// TWCR bits (22.9.2).
const TWINT: u8 = 1 << 7;
const TWEA: u8 = 1 << 6;
const TWSTA: u8 = 1 << 5;
const TWSTO: u8 = 1 << 4;
const TWEN: u8 = 1 << 2;

// Status codes, TWSR with the prescaler bits masked (tables 22-3, 22-4).
const START: u8 = 0x08;
const REPEATED_START: u8 = 0x10;
const MT_SLA_ACK: u8 = 0x18;
const MT_SLA_NACK: u8 = 0x20;
const MT_DATA_ACK: u8 = 0x28;
const MT_DATA_NACK: u8 = 0x30;
const ARBITRATION_LOST: u8 = 0x38;
const MR_SLA_ACK: u8 = 0x40;
const MR_SLA_NACK: u8 = 0x48;
const MR_DATA_ACK: u8 = 0x50;
const MR_DATA_NACK: u8 = 0x58;

/// Polls of TWINT before giving up: one byte at 400 kHz is 22.5 us = 360 cycles and a poll
/// is under 10 cycles, so this allows well over 1 ms (slave clock stretching included).
const TWINT_POLLS: u16 = 4000;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TwiError {
    AddressNack,
    DataNack,
    ArbitrationLost,
    /// TWINT never came: no pull-ups, SDA/SCL shorted, or a slave holding SCL low.
    Timeout,
    /// A status code that does not fit the step (bus error 0x00 and the like).
    UnexpectedStatus(u8),
}

impl i2c::Error for TwiError {
    fn kind(&self) -> ErrorKind {
        match self {
            TwiError::AddressNack => ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address),
            TwiError::DataNack => ErrorKind::NoAcknowledge(NoAcknowledgeSource::Data),
            TwiError::ArbitrationLost => ErrorKind::ArbitrationLoss,
            TwiError::Timeout => ErrorKind::Other,
            TwiError::UnexpectedStatus(_) => ErrorKind::Bus,
        }
    }
}

pub struct Twi {
    twi: TWI,
}

impl Twi {
    /// Enables the TWI at 400 kHz. SDA = PC4 (A4), SCL = PC5 (A5); the caller enables the
    /// pins' internal pull-ups (the sensor breakouts carry their own as well).
    pub fn new(twi: TWI) -> Self {
        twi.twsr().write(|w| w.twps().prescaler_1());
        twi.twbr().write(|w| w.set(TWBR_VALUE));
        let mut t = Twi { twi };
        t.control(TWEN);
        t
    }

    fn control(&mut self, bits: u8) {
        // SAFETY: TWCR accepts any bit pattern; the values used here are the datasheet's
        // command sequences (22.6).
        self.twi.twcr().write(|w| unsafe { w.bits(bits) });
    }

    /// Waits for the current step to finish; returns the status code.
    fn wait(&mut self) -> Result<u8, TwiError> {
        for _ in 0..TWINT_POLLS {
            if self.twi.twcr().read().bits() & TWINT != 0 {
                return Ok(self.twi.twsr().read().bits() & 0xF8);
            }
        }
        // Recover the peripheral: disabling TWEN releases SDA/SCL (22.9.2).
        self.control(0);
        self.control(TWEN);
        Err(TwiError::Timeout)
    }

    fn start(&mut self) -> Result<(), TwiError> {
        self.control(TWINT | TWSTA | TWEN);
        match self.wait()? {
            START | REPEATED_START => Ok(()),
            ARBITRATION_LOST => Err(TwiError::ArbitrationLost),
            other => Err(TwiError::UnexpectedStatus(other)),
        }
    }

    fn stop(&mut self) {
        self.control(TWINT | TWSTO | TWEN);
        // TWSTO clears itself when the STOP is on the bus; bounded like every wait.
        for _ in 0..TWINT_POLLS {
            if self.twi.twcr().read().bits() & TWSTO == 0 {
                break;
            }
        }
    }

    fn address(&mut self, address: SevenBitAddress, read: bool) -> Result<(), TwiError> {
        self.twi
            .twdr()
            .write(|w| w.set((address << 1) | u8::from(read)));
        self.control(TWINT | TWEN);
        match self.wait()? {
            MT_SLA_ACK | MR_SLA_ACK => Ok(()),
            MT_SLA_NACK | MR_SLA_NACK => Err(TwiError::AddressNack),
            ARBITRATION_LOST => Err(TwiError::ArbitrationLost),
            other => Err(TwiError::UnexpectedStatus(other)),
        }
    }

    fn write_byte(&mut self, byte: u8) -> Result<(), TwiError> {
        self.twi.twdr().write(|w| w.set(byte));
        self.control(TWINT | TWEN);
        match self.wait()? {
            MT_DATA_ACK => Ok(()),
            MT_DATA_NACK => Err(TwiError::DataNack),
            ARBITRATION_LOST => Err(TwiError::ArbitrationLost),
            other => Err(TwiError::UnexpectedStatus(other)),
        }
    }

    /// Reads one byte, answering ACK (more to come) or NACK (last byte of the read).
    fn read_byte(&mut self, ack: bool) -> Result<u8, TwiError> {
        self.control(TWINT | TWEN | if ack { TWEA } else { 0 });
        match self.wait()? {
            MR_DATA_ACK | MR_DATA_NACK => Ok(self.twi.twdr().read().bits()),
            ARBITRATION_LOST => Err(TwiError::ArbitrationLost),
            other => Err(TwiError::UnexpectedStatus(other)),
        }
    }

    fn run(
        &mut self,
        address: SevenBitAddress,
        operations: &mut [Operation<'_>],
    ) -> Result<(), TwiError> {
        // embedded-hal 1.0 contract: START before the first operation, repeated START only
        // where the direction changes (adjacent operations of one kind are one transfer),
        // NACK on the last byte of each read transfer, STOP at the end.
        let mut previous_read: Option<bool> = None;
        let count = operations.len();
        for i in 0..count {
            let next_is_read = matches!(operations.get(i + 1), Some(Operation::Read(_)));
            let Some(op) = operations.get_mut(i) else {
                break;
            };
            let is_read = matches!(op, Operation::Read(_));
            if previous_read != Some(is_read) {
                self.start()?;
                self.address(address, is_read)?;
            }
            match op {
                Operation::Write(bytes) => {
                    for &b in bytes.iter() {
                        self.write_byte(b)?;
                    }
                }
                Operation::Read(buf) => {
                    let last = buf.len().wrapping_sub(1);
                    for (j, slot) in buf.iter_mut().enumerate() {
                        *slot = self.read_byte(next_is_read || j != last)?;
                    }
                }
            }
            previous_read = Some(is_read);
        }
        Ok(())
    }
}

impl i2c::ErrorType for Twi {
    type Error = TwiError;
}

impl i2c::I2c for Twi {
    fn transaction(
        &mut self,
        address: SevenBitAddress,
        operations: &mut [Operation<'_>],
    ) -> Result<(), Self::Error> {
        let result = self.run(address, operations);
        // Always release the bus, also after a NACK, so the next transaction starts clean.
        self.stop();
        result
    }
}
