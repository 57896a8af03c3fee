//! Finding the sensor board among the computer's serial ports.
//!
//! Detection reads Linux sysfs directly (`/sys/class/tty/*/device` and the USB device
//! directory above it) instead of libudev, so the agent builds and runs without the
//! libudev development package. On other systems use `--port`.

use std::path::{Path, PathBuf};

use crate::messages::Msg;

/// A USB serial adapter or board that telearm firmware runs behind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KnownBoard {
    pub vid: u16,
    pub pid: u16,
    pub name: &'static str,
}

/// USB vendor/product IDs of the supported boards.
pub const KNOWN_BOARDS: &[KnownBoard] = &[
    // The Pico firmware's own USB CDC device (firmware/boards/pico).
    KnownBoard {
        vid: 0x2E8A,
        pid: 0x000A,
        name: "Raspberry Pi Pico (telearm firmware)",
    },
    // Arduino Nano clones carry a WCH CH340 USB-UART bridge...
    KnownBoard {
        vid: 0x1A86,
        pid: 0x7523,
        name: "Arduino Nano (CH340)",
    },
    // ...original Nanos an FTDI FT232RL.
    KnownBoard {
        vid: 0x0403,
        pid: 0x6001,
        name: "Arduino Nano (FT232R)",
    },
];

/// A serial port that looks like a telearm board.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DetectedPort {
    /// Device path to open, e.g. `/dev/ttyACM0`.
    pub path: PathBuf,
    pub board: KnownBoard,
}

/// Lists the serial ports whose USB IDs match [`KNOWN_BOARDS`], sorted by path.
///
/// `sysfs_tty` is `/sys/class/tty` in production (a directory tree in tests) and `dev`
/// is `/dev`.
pub fn detect_boards(sysfs_tty: &Path, dev: &Path) -> Vec<DetectedPort> {
    let Ok(entries) = std::fs::read_dir(sysfs_tty) else {
        return Vec::new();
    };
    let mut found: Vec<DetectedPort> = entries
        .filter_map(Result::ok)
        .filter_map(|entry| {
            let name = entry.file_name();
            let (vid, pid) = usb_ids(&entry.path().join("device"))?;
            let board = KNOWN_BOARDS.iter().find(|b| b.vid == vid && b.pid == pid)?;
            Some(DetectedPort {
                path: dev.join(name),
                board: *board,
            })
        })
        .collect();
    found.sort_by(|a, b| a.path.cmp(&b.path));
    found
}

/// The USB serial ports there are (`ttyACM*`, `ttyUSB*` with a USB device behind them),
/// whatever their IDs, sorted: what to offer when `--port` names none of them.
pub fn usb_serial_ports(sysfs_tty: &Path, dev: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(sysfs_tty) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .filter(|entry| usb_ids(&entry.path().join("device")).is_some())
        .map(|entry| dev.join(entry.file_name()))
        .collect();
    found.sort();
    found
}

/// Which command asks for a board (the advice differs: `calibrate --simulate` takes no
/// exercise).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Advice {
    Run,
    Calibrate,
}

impl Advice {
    fn msg(self) -> Msg {
        match self {
            Advice::Run => Msg::AdviceRun,
            Advice::Calibrate => Msg::AdviceCalibrate,
        }
    }
}

/// Why no port was chosen.
#[derive(Debug, Clone, PartialEq)]
pub enum PortError {
    /// No known board is plugged in.
    NoBoard(Advice),
    /// Several known boards: the patient must choose.
    Several(Vec<String>),
    /// `--port` names a path that does not exist (a typo, not an unplugged cable: a
    /// board's device node exists while it is plugged in).
    DoesNotExist { port: String, others: Vec<String> },
}

impl std::fmt::Display for PortError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.msg().fmt(f)
    }
}

impl std::error::Error for PortError {}

impl PortError {
    /// The message, to say in another language.
    pub fn msg(&self) -> Msg {
        match self {
            PortError::NoBoard(a) => Msg::NoBoardFound {
                advice: Box::new(a.msg()),
            },
            PortError::Several(ports) => Msg::SeveralBoards {
                ports: ports.clone(),
            },
            PortError::DoesNotExist { port, others } => Msg::PortDoesNotExist {
                port: port.clone(),
                others: others.clone(),
            },
        }
    }
}

/// The one telearm board plugged in (`sysfs_tty`, `dev` as for [`detect_boards`]).
pub fn find_board(sysfs_tty: &Path, dev: &Path, advice: Advice) -> Result<DetectedPort, PortError> {
    let found = detect_boards(sysfs_tty, dev);
    match found.as_slice() {
        [] => Err(PortError::NoBoard(advice)),
        [one] => Ok(one.clone()),
        many => Err(PortError::Several(
            many.iter().map(|p| p.path.display().to_string()).collect(),
        )),
    }
}

/// Checks that a port given by name exists; if not, the error lists the ports that do
/// (the telearm boards found, else every USB serial port).
pub fn check_port(path: &Path, sysfs_tty: &Path, dev: &Path) -> Result<(), PortError> {
    if path.exists() {
        return Ok(());
    }
    let mut others: Vec<String> = detect_boards(sysfs_tty, dev)
        .iter()
        .map(|p| p.path.display().to_string())
        .collect();
    if others.is_empty() {
        others = usb_serial_ports(sysfs_tty, dev)
            .iter()
            .map(|p| p.display().to_string())
            .collect();
    }
    Err(PortError::DoesNotExist {
        port: path.display().to_string(),
        others,
    })
}

/// Finds the board on this computer's ports for a command line (`run`, `calibrate`),
/// saying which one was found.
pub fn detect_port(advice: Advice) -> Result<PathBuf, PortError> {
    let one = find_board(Path::new(SYSFS_TTY), Path::new("/dev"), advice)?;
    eprintln!(
        "{}",
        Msg::BoardFound {
            name: one.board.name.into(),
            port: one.path.display().to_string(),
        }
    );
    Ok(one.path)
}

/// Where Linux lists the serial ports.
pub const SYSFS_TTY: &str = "/sys/class/tty";

/// Walks up from a tty's `device` link to the USB device directory holding
/// `idVendor`/`idProduct` (one level for CDC-ACM interfaces, two for USB-UART bridges).
fn usb_ids(device_link: &Path) -> Option<(u16, u16)> {
    let mut dir = std::fs::canonicalize(device_link).ok()?;
    for _ in 0..4 {
        let vid = read_hex_u16(&dir.join("idVendor"));
        let pid = read_hex_u16(&dir.join("idProduct"));
        if let (Some(vid), Some(pid)) = (vid, pid) {
            return Some((vid, pid));
        }
        dir = dir.parent()?.to_path_buf();
    }
    None
}

fn read_hex_u16(path: &Path) -> Option<u16> {
    let text = std::fs::read_to_string(path).ok()?;
    u16::from_str_radix(text.trim(), 16).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Builds a sysfs-like tree: usb device dir with IDs, an interface dir below it, and
    /// a tty entry whose `device` link points at the interface (as CDC-ACM does) or at a
    /// port dir one level deeper (as USB-UART bridges do).
    fn fake_tty(root: &Path, tty: &str, vid: &str, pid: &str, depth: usize) {
        let usb = root.join("devices").join(format!("usb-{tty}"));
        std::fs::create_dir_all(&usb).unwrap();
        std::fs::write(usb.join("idVendor"), format!("{vid}\n")).unwrap();
        std::fs::write(usb.join("idProduct"), format!("{pid}\n")).unwrap();
        let mut target = usb.join("1-1:1.0");
        for level in 1..depth {
            target = target.join(format!("port{level}"));
        }
        std::fs::create_dir_all(&target).unwrap();
        let class = root.join("class").join(tty);
        std::fs::create_dir_all(&class).unwrap();
        std::os::unix::fs::symlink(&target, class.join("device")).unwrap();
    }

    #[test]
    fn finds_known_boards_and_ignores_others() {
        let tmp = tempfile::tempdir().unwrap();
        fake_tty(tmp.path(), "ttyACM0", "2e8a", "000a", 1);
        fake_tty(tmp.path(), "ttyUSB0", "1a86", "7523", 2);
        fake_tty(tmp.path(), "ttyUSB1", "10c4", "ea60", 2); // a CP2102 we do not ship
        std::fs::create_dir_all(tmp.path().join("class/ttyS0")).unwrap(); // no device link
        let found = detect_boards(&tmp.path().join("class"), Path::new("/dev"));
        let paths: Vec<_> = found.iter().map(|p| p.path.clone()).collect();
        assert_eq!(
            paths,
            vec![PathBuf::from("/dev/ttyACM0"), PathBuf::from("/dev/ttyUSB0")]
        );
        assert_eq!(found[0].board.name, "Raspberry Pi Pico (telearm firmware)");
        assert_eq!(found[1].board.pid, 0x7523);
    }

    /// A mistyped `--port` is named as missing, with the ports that exist; the advice
    /// without a board fits the command (`calibrate --simulate` takes no exercise).
    #[test]
    fn a_missing_port_lists_the_ports_that_exist() {
        let tmp = tempfile::tempdir().unwrap();
        fake_tty(tmp.path(), "ttyUSB1", "10c4", "ea60", 2);
        let class = tmp.path().join("class");
        let err = check_port(Path::new("/dev/ttyUSB9"), &class, Path::new("/dev")).unwrap_err();
        assert_eq!(
            err.to_string(),
            "/dev/ttyUSB9 does not exist; the serial ports that do: /dev/ttyUSB1 (without \
             --port the board is found by itself)"
        );
        fake_tty(tmp.path(), "ttyACM0", "2e8a", "000a", 1);
        let err = check_port(Path::new("/dev/ttyUSB9"), &class, Path::new("/dev")).unwrap_err();
        assert!(
            matches!(&err, PortError::DoesNotExist { others, .. } if others == &["/dev/ttyACM0"]),
            "{err:?}"
        );
        assert!(check_port(tmp.path(), &class, Path::new("/dev")).is_ok());
        let empty = tmp.path().join("none");
        let run = find_board(&empty, Path::new("/dev"), Advice::Run).unwrap_err();
        assert!(
            run.to_string().contains("--simulate shoulder_flexion"),
            "{run}"
        );
        let cal = find_board(&empty, Path::new("/dev"), Advice::Calibrate).unwrap_err();
        assert!(
            cal.to_string().contains("--simulate to try") && !cal.to_string().contains("shoulder"),
            "{cal}"
        );
    }

    #[test]
    fn missing_sysfs_gives_nothing() {
        assert!(detect_boards(Path::new("/nonexistent/sysfs"), Path::new("/dev")).is_empty());
    }
}
