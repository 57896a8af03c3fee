//! Register-level driver tests: exact I2C transaction lists (embedded-hal-mock), with the
//! expected bytes written out from the datasheets, not from the drivers' constants.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use embedded_hal::i2c::ErrorKind;
use embedded_hal_mock::eh1::delay::{CheckedDelay, Transaction as DelayTx};
use embedded_hal_mock::eh1::i2c::{Mock as I2cMock, Transaction as Tx};
use telearm_firmware::{
    Ak8963, GyroDlpf, ImuConfig, MagRate, Mpu9250, Tca9548a, ak8963, mpu9250, tca9548a,
};
use telearm_protocol::sample_flags::{MAG_FRESH, MAG_OVERFLOW, MAG_OVERRUN};

// ---------------------------------------------------------------- TCA9548A

#[test]
fn tca_select_writes_one_hot_control_byte() {
    // TCA9548A datasheet 8.6.1: bit n of the control byte enables channel n.
    let expectations = [
        Tx::write(0x72, vec![0b0000_1000]),
        Tx::write(0x72, vec![0b1000_0000]),
        Tx::write(0x72, vec![0b0000_0001]),
        Tx::write(0x72, vec![0x00]),
    ];
    let mut i2c = I2cMock::new(&expectations);
    let mut mux = Tca9548a::new(&mut i2c, 0x72);
    mux.select(3).unwrap();
    mux.select(7).unwrap();
    mux.select(0).unwrap();
    mux.deselect().unwrap();
    i2c.done();
}

#[test]
fn tca_reads_control_back() {
    let expectations = [Tx::write(0x77, vec![0x20]), Tx::read(0x77, vec![0x20])];
    let mut i2c = I2cMock::new(&expectations);
    let mut mux = Tca9548a::new(&mut i2c, 0x77);
    mux.select(5).unwrap();
    assert_eq!(mux.control().unwrap(), 0x20);
    i2c.done();
}

#[test]
fn tca_rejects_channel_8_without_bus_traffic() {
    let mut i2c = I2cMock::new(&[]);
    let mut mux = Tca9548a::new(&mut i2c, 0x70);
    assert_eq!(mux.select(8), Err(tca9548a::Error::InvalidChannel(8)));
    i2c.done();
}

#[test]
fn tca_absent_address_reports_bus_error() {
    let expectations = [Tx::write(0x74, vec![0x00]).with_error(ErrorKind::Other)];
    let mut i2c = I2cMock::new(&expectations);
    let mut mux = Tca9548a::new(&mut i2c, 0x74);
    assert_eq!(mux.deselect(), Err(tca9548a::Error::I2c(ErrorKind::Other)));
    i2c.done();
}

#[test]
fn tca_address_pins() {
    // 0x70 + A2 A1 A0 (datasheet table "address reference").
    assert_eq!(tca9548a::address_from_pins(false, false, false), 0x70);
    assert_eq!(tca9548a::address_from_pins(false, true, true), 0x73);
    assert_eq!(tca9548a::address_from_pins(true, false, false), 0x74);
    assert_eq!(tca9548a::address_from_pins(true, true, true), 0x77);
}

// ---------------------------------------------------------------- MPU-9250

/// Register writes of a default bring-up after reset, bytes from the register map:
/// PWR_MGMT_1 (0x6B) = 0x01 CLKSEL auto/PLL; PWR_MGMT_2 (0x6C) = 0; CONFIG (0x1A) =
/// DLPF_CFG 3 (41 Hz); SMPLRT_DIV (0x19) = 9 (1 kHz / 10 = 100 Hz); GYRO_CONFIG (0x1B) =
/// FS_SEL 3 << 3 = 0x18 (+-2000 dps); ACCEL_CONFIG (0x1C) = 0x18 (+-16 g); ACCEL_CONFIG2
/// (0x1D) = A_DLPFCFG 3 (44.8 Hz); INT_PIN_CFG (0x37) = BYPASS_EN 0x02.
fn default_configure_writes(addr: u8) -> Vec<Tx> {
    vec![
        Tx::write(addr, vec![0x6B, 0x01]),
        Tx::write(addr, vec![0x6C, 0x00]),
        Tx::write(addr, vec![0x1A, 0x03]),
        Tx::write(addr, vec![0x19, 0x09]),
        Tx::write(addr, vec![0x1B, 0x18]),
        Tx::write(addr, vec![0x1C, 0x18]),
        Tx::write(addr, vec![0x1D, 0x03]),
        Tx::write(addr, vec![0x37, 0x02]),
    ]
}

#[test]
fn mpu_init_checks_id_resets_waits_and_configures() {
    let mut expectations = vec![
        Tx::write_read(0x68, vec![0x75], vec![0x71]),
        Tx::write(0x68, vec![0x6B, 0x80]), // H_RESET
    ];
    expectations.extend(default_configure_writes(0x68));
    let mut i2c = I2cMock::new(&expectations);
    let mut delay = CheckedDelay::new(&[DelayTx::delay_us(100_000)]);
    let variant = Mpu9250::new(&mut i2c, 0x68)
        .init(&mut delay, &ImuConfig::default())
        .unwrap();
    assert_eq!(variant, mpu9250::Variant::Mpu9250);
    i2c.done();
    delay.done();
}

#[test]
fn mpu_accepts_mpu9255_and_rejects_mpu6500() {
    let expectations = [
        Tx::write_read(0x69, vec![0x75], vec![0x73]),
        Tx::write_read(0x69, vec![0x75], vec![0x70]),
    ];
    let mut i2c = I2cMock::new(&expectations);
    let mut mpu = Mpu9250::new(&mut i2c, 0x69);
    assert_eq!(mpu.check_who_am_i(), Ok(mpu9250::Variant::Mpu9255));
    assert_eq!(
        mpu.check_who_am_i(),
        Err(mpu9250::Error::UnexpectedWhoAmI(0x70))
    );
    i2c.done();
}

#[test]
fn mpu_configure_without_bypass_and_other_ranges() {
    let config = ImuConfig {
        gyro_range: mpu9250::GyroRange::Dps500,
        accel_range: mpu9250::AccelRange::G4,
        gyro_dlpf: GyroDlpf::Hz92,
        accel_dlpf: mpu9250::AccelDlpf::Hz99,
        sample_rate_divider: ImuConfig::divider_for_rate(200),
        bypass: false,
    };
    let expectations = [
        Tx::write(0x69, vec![0x6B, 0x01]),
        Tx::write(0x69, vec![0x6C, 0x00]),
        Tx::write(0x69, vec![0x1A, 0x02]),
        Tx::write(0x69, vec![0x19, 0x04]), // 1000 / (1 + 4) = 200 Hz
        Tx::write(0x69, vec![0x1B, 0x08]), // FS_SEL 1 << 3
        Tx::write(0x69, vec![0x1C, 0x08]),
        Tx::write(0x69, vec![0x1D, 0x02]),
        Tx::write(0x69, vec![0x37, 0x00]),
    ];
    let mut i2c = I2cMock::new(&expectations);
    Mpu9250::new(&mut i2c, 0x69).configure(&config).unwrap();
    i2c.done();
}

#[test]
fn mpu_divider_for_rate() {
    // SMPLRT_DIV = 1000 Hz / rate - 1 (register 25).
    assert_eq!(ImuConfig::divider_for_rate(100), 9);
    assert_eq!(ImuConfig::divider_for_rate(200), 4);
    assert_eq!(ImuConfig::divider_for_rate(125), 7);
    assert_eq!(ImuConfig::divider_for_rate(50), 19);
    assert_eq!(ImuConfig::divider_for_rate(4), 249);
    assert_eq!(ImuConfig::divider_for_rate(1), 249);
}

#[test]
fn mpu_burst_read_is_14_big_endian_bytes_from_accel_xout_h() {
    // AX=0x1234=4660, AY=0xFF38=-200, AZ=0x0800=2048 (1 g at +-16 g), TEMP=0x0000,
    // GX=0x8000=-32768, GY=0x7FFF=32767, GZ=0x00A4=164 (10 dps at 16.4 LSB/dps).
    let bytes = vec![
        0x12, 0x34, 0xFF, 0x38, 0x08, 0x00, 0x00, 0x00, 0x80, 0x00, 0x7F, 0xFF, 0x00, 0xA4,
    ];
    let expectations = [Tx::write_read(0x68, vec![0x3B], bytes)];
    let mut i2c = I2cMock::new(&expectations);
    let m = Mpu9250::new(&mut i2c, 0x68).read_motion().unwrap();
    assert_eq!(m.accel, [4660, -200, 2048]);
    assert_eq!(m.temp, 0);
    assert_eq!(m.gyro, [-32768, 32767, 164]);
    i2c.done();
}

#[test]
fn mpu_read_error_is_reported() {
    let expectations = [Tx::write_read(0x68, vec![0x3B], vec![0; 14]).with_error(ErrorKind::Bus)];
    let mut i2c = I2cMock::new(&expectations);
    let err = Mpu9250::new(&mut i2c, 0x68).read_motion().unwrap_err();
    assert_eq!(err, mpu9250::Error::I2c(ErrorKind::Bus));
    i2c.done();
}

// ---------------------------------------------------------------- AK8963

#[test]
fn ak_init_reads_asa_through_fuse_rom_and_starts_mode_2() {
    // Datasheet 6.3: power-down, 100 us, fuse ROM (CNTL1 0x0F), read ASAX..ASAZ
    // (0x10..0x12), power-down, 100 us, CNTL1 = BIT(16-bit) | MODE 0110 = 0x16.
    let expectations = [
        Tx::write_read(0x0C, vec![0x00], vec![0x48]),
        Tx::write(0x0C, vec![0x0A, 0x00]),
        Tx::write(0x0C, vec![0x0A, 0x0F]),
        Tx::write_read(0x0C, vec![0x10], vec![0xB0, 0xB1, 0xA5]),
        Tx::write(0x0C, vec![0x0A, 0x00]),
        Tx::write(0x0C, vec![0x0A, 0x16]),
    ];
    let mut i2c = I2cMock::new(&expectations);
    let mut delay = CheckedDelay::new(&[DelayTx::delay_us(100), DelayTx::delay_us(100)]);
    let asa = Ak8963::new(&mut i2c)
        .init(&mut delay, MagRate::Hz100)
        .unwrap();
    assert_eq!(asa, [0xB0, 0xB1, 0xA5]);
    i2c.done();
    delay.done();
}

#[test]
fn ak_8hz_mode_is_0x12() {
    let expectations = [Tx::write(0x0C, vec![0x0A, 0x12])];
    let mut i2c = I2cMock::new(&expectations);
    Ak8963::new(&mut i2c)
        .start_continuous(MagRate::Hz8)
        .unwrap();
    i2c.done();
}

#[test]
fn ak_wrong_wia_is_rejected() {
    let expectations = [Tx::write_read(0x0C, vec![0x00], vec![0x00])];
    let mut i2c = I2cMock::new(&expectations);
    assert_eq!(
        Ak8963::new(&mut i2c).check_wia(),
        Err(ak8963::Error::UnexpectedWia(0x00))
    );
    i2c.done();
}

/// One 8-byte read from ST1 (0x02): ST1, HXL, HXH, HYL, HYH, HZL, HZH, ST2.
fn mag_read(st1: u8, st2: u8) -> Tx {
    // HX = 0x0102 = 258, HY = 0xFF9C = -100, HZ = 0x8000 = -32768 (little-endian).
    Tx::write_read(
        0x0C,
        vec![0x02],
        vec![st1, 0x02, 0x01, 0x9C, 0xFF, 0x00, 0x80, st2],
    )
}

#[test]
fn ak_read_with_data_ready() {
    let mut i2c = I2cMock::new(&[mag_read(0x01, 0x10)]); // ST2.BITM = 16-bit
    let r = Ak8963::new(&mut i2c).read().unwrap();
    assert_eq!(r.raw, [258, -100, -32768]);
    assert!(r.data_ready && !r.overrun && !r.overflow);
    assert_eq!(r.sample_flags(), MAG_FRESH);
    i2c.done();
}

#[test]
fn ak_read_without_data_ready_is_not_fresh() {
    let mut i2c = I2cMock::new(&[mag_read(0x00, 0x10)]);
    let r = Ak8963::new(&mut i2c).read().unwrap();
    assert!(!r.data_ready);
    assert_eq!(r.sample_flags(), 0);
    i2c.done();
}

#[test]
fn ak_read_overflow_and_overrun_flags() {
    // ST1 = DRDY | DOR (0x03), ST2 = BITM | HOFL (0x18).
    let mut i2c = I2cMock::new(&[mag_read(0x03, 0x18)]);
    let r = Ak8963::new(&mut i2c).read().unwrap();
    assert!(r.data_ready && r.overrun && r.overflow);
    assert_eq!(r.sample_flags(), MAG_FRESH | MAG_OVERFLOW | MAG_OVERRUN);
    i2c.done();
}

#[test]
fn ak_nack_is_a_bus_error() {
    let expectations =
        [
            Tx::write_read(0x0C, vec![0x02], vec![0; 8]).with_error(ErrorKind::NoAcknowledge(
                embedded_hal::i2c::NoAcknowledgeSource::Address,
            )),
        ];
    let mut i2c = I2cMock::new(&expectations);
    let err = Ak8963::new(&mut i2c).read().unwrap_err();
    assert!(matches!(
        err,
        ak8963::Error::I2c(ErrorKind::NoAcknowledge(_))
    ));
    i2c.done();
}
