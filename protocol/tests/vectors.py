#!/usr/bin/env python3
"""Writes protocol/tests/vectors.txt: wire test vectors for docs/serial-protocol.md.

An implementation independent of the Rust crate: struct.pack for the little-endian
layout, binascii.crc_hqx(data, 0xFFFF) for CRC-16/CCITT-FALSE (crc_hqx is the
non-reflected 0x1021 CRC; with init 0xFFFF it is CCITT-FALSE, check 0x29B1), and the
COBS encoder of Cheshire & Baker written out below. tests/vectors.rs checks the Rust
encoder and decoder against the file both ways. Rerun after a deliberate format change:
    python3 protocol/tests/vectors.py > protocol/tests/vectors.txt
"""
import binascii
import struct

assert binascii.crc_hqx(b"123456789", 0xFFFF) == 0x29B1


def cobs(raw: bytes) -> bytes:
    out = bytearray()
    block = bytearray()
    for b in raw:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block = bytearray()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(0xFF)
                out += block
                block = bytearray()
                full = True
                continue
        full = False
    # A frame ending exactly on a full block needs no trailing empty block.
    if not (raw and block == bytearray() and full):
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def frame(ftype: int, payload: bytes, version: int = 1) -> bytes:
    body = bytes([version, ftype]) + payload
    crc = binascii.crc_hqx(body, 0xFFFF)
    return cobs(body + struct.pack("<H", crc)) + b"\x00"


def sample(seq, t_us, idx, gyro, accel, mag, flags):
    p = struct.pack("<IIB3h3h3hB", seq, t_us, idx, *gyro, *accel, *mag, flags)
    assert len(p) == 28
    fields = (f"sample seq={seq} t_us={t_us} sensor_index={idx} "
              f"gyro={','.join(map(str, gyro))} accel={','.join(map(str, accel))} "
              f"mag={','.join(map(str, mag))} flags={flags}")
    return frame(2, p), fields


def status(t_us, event, idx, mask, i2c, dropped):
    p = struct.pack("<IBBQII", t_us, event, idx, mask, i2c, dropped)
    assert len(p) == 22
    fields = (f"status t_us={t_us} event={event} sensor_index={idx} present_mask={mask:#x} "
              f"i2c_errors={i2c} dropped_samples={dropped}")
    return frame(3, p), fields


def hello(fw, board, device_id, gyro_fs, accel_fs, mag_bits, rate, mag_rate, dlpf, slots):
    p = struct.pack("<3BBQHBBHBBB", *fw, board, device_id, gyro_fs, accel_fs, mag_bits,
                    rate, mag_rate, dlpf, len(slots))
    assert len(p) == 21
    for (i, mux, ch, imu, asa) in slots:
        p += struct.pack("<4B3B", i, mux, ch, imu, *asa)
    assert len(p) == 21 + 7 * len(slots)
    s = ";".join(f"{i}:{mux:#x}:{ch}:{imu:#x}:{asa[0]}:{asa[1]}:{asa[2]}"
                 for (i, mux, ch, imu, asa) in slots)
    fields = (f"hello firmware_version={'.'.join(map(str, fw))} board={board} "
              f"device_id={device_id:#018x} gyro_full_scale_dps={gyro_fs} "
              f"accel_full_scale_g={accel_fs} mag_bits={mag_bits} sample_rate_hz={rate} "
              f"mag_rate_hz={mag_rate} dlpf_cfg={dlpf} sensors={s or '-'}")
    return frame(1, p), fields


vectors = []
vectors.append(("sample_zero",) + sample(0, 0, 0, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0))
# Thesis offsets (BRIEF): gyro bias, accel offsets and 1 g at +-2 g; magnetometer
# hard-iron offsets of the thesis sensor.
vectors.append(("sample_thesis",) + sample(1234567, 60_000_000, 2, (61, -146, -130),
                                           (-343, 1974, 15835), (-10, -138, 208), 1))
vectors.append(("sample_extremes",) + sample(0xFFFFFFFF, 0xFFFFFFFF, 63,
                                             (-32768, 32767, -1), (32767, -32768, 1),
                                             (-32768, 0, 32767), 7))
vectors.append(("status_periodic",) + status(1_000_000, 0, 0xFF, 0xF, 3, 0))
vectors.append(("status_sensor_lost",) + status(123_456_789, 1, 2, 0xB, 17, 5))
vectors.append(("status_all_64",) + status(0xFFFFFFFF, 2, 63, 0xFFFFFFFFFFFFFFFF,
                                           0xFFFFFFFF, 0xFFFFFFFF))
vectors.append(("hello_nano_no_sensors",) + hello((0, 1, 0), 2, 0x0123456789ABCDEF, 2000, 16,
                                                  16, 100, 100, 3, []))
vectors.append(("hello_pico_thesis_4",) + hello(
    (1, 2, 3), 1, 0xE660583883724A2E, 500, 4, 16, 100, 100, 2,
    [(i, 0x70, i, 0x68, (0xB0, 0xB2, 0xA5)) for i in range(4)]))
# Synthetic: every byte of the sensor map non-zero, so COBS needs full 0xFF blocks.
vectors.append(("hello_64_long_runs",) + hello(
    (9, 8, 7), 3, 0xFFFFFFFFFFFFFFFF, 250, 2, 14, 200, 8, 1,
    [(i + 1, 0x70 + i // 8, 1 + i % 7, 0x69, (0x80 + i, 0x81, 0xFF - i)) for i in range(64)]))

errors = []
good = vectors[1][1]
bad = bytearray(good)
bad[12] ^= 0x04  # a data byte (gyro x low), not a COBS code byte
errors.append(("err_bit_flip", bytes(bad), "error=crc"))
errors.append(("err_version_2", frame(2, bytes(28), version=2), "error=unknown_version"))
errors.append(("err_type_9", frame(9, b"\x01\x02"), "error=unknown_type"))
errors.append(("err_cut", good[:12] + b"\x00", "error=truncated"))
errors.append(("err_sample_27", frame(2, bytes(range(1, 28))), "error=length"))
errors.append(("err_status_event_7", frame(3, struct.pack("<IBBQII", 1, 7, 0, 0, 0, 0)),
               "error=invalid_field"))
errors.append(("err_runt", b"\x02\x01\x00", "error=framing"))

print("# telearm serial protocol test vectors, written by protocol/tests/vectors.py.")
print("# name | on-wire bytes (hex, delimiter included) | decoded fields or error")
for name, wire, fields in vectors + errors:
    print(f"{name} | {wire.hex(' ')} | {fields}")
