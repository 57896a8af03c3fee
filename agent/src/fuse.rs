//! `telearm-agent fuse`: offline orientation estimation for one sensor.
//!
//! Reads `t,gx,gy,gz,ax,ay,az,mx,my,mz` (BRIEF.md; `.csv.gz` accepted), runs the same
//! [`OrientationFilter`] the live agent runs, writes `t,qw,qx,qy,qz`, one row per input row.

use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::Context;
use nalgebra::Vector3;
use telearm_motion::ekf::{FilterSettings, ImuSample, OrientationFilter};

use crate::csv_input::{CsvReader, check_time_order};

#[derive(clap::Args)]
pub struct FuseArgs {
    /// Input IMU CSV: t,gx,gy,gz,ax,ay,az,mx,my,mz
    #[arg(long)]
    pub input: std::path::PathBuf,
    /// Output orientation CSV: t,qw,qx,qy,qz
    #[arg(long)]
    pub output: std::path::PathBuf,
    /// Ignore the magnetometer (6D: heading is then arbitrary)
    #[arg(long)]
    pub no_mag: bool,
}

/// Columns of the input, in the order the code reads them.
pub const IMU_COLUMNS: [&str; 10] = ["t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz"];

/// Reads one IMU sample from columns `first..first + 10` of `IMU_COLUMNS` order
/// (t, gyro, accel, mag); magnetometer cells may be empty/NaN (all three, or none).
pub fn read_imu_sample(
    rec: &crate::csv_input::Record<'_>,
    first: usize,
) -> Result<ImuSample, crate::csv_input::CsvError> {
    let t_s = rec.f64(first)?;
    let v = |i: usize| -> Result<Vector3<f64>, crate::csv_input::CsvError> {
        Ok(Vector3::new(
            rec.f64(first + i)?,
            rec.f64(first + i + 1)?,
            rec.f64(first + i + 2)?,
        ))
    };
    let gyro_rad_s = v(1)?;
    let accel_m_s2 = v(4)?;
    let mx = rec.opt_f64(first + 7)?;
    let my = rec.opt_f64(first + 8)?;
    let mz = rec.opt_f64(first + 9)?;
    let mag = match (mx, my, mz) {
        (Some(x), Some(y), Some(z)) => Some(Vector3::new(x, y, z)),
        (None, None, None) => None,
        _ => {
            let col = [mx, my, mz].iter().position(Option::is_none).unwrap_or(0);
            return Err(rec.cell_error(
                first + 7 + col,
                "magnetometer cells must be all present or all empty/NaN in a row",
            ));
        }
    };
    Ok(ImuSample {
        t_s,
        gyro_rad_s,
        accel_m_s2,
        mag,
    })
}

pub fn run(args: &FuseArgs) -> anyhow::Result<()> {
    let settings = FilterSettings {
        use_magnetometer: !args.no_mag,
        ..FilterSettings::default()
    };
    fuse_file(&args.input, &args.output, settings, true)
}

/// The whole `fuse` command on files; `progress` draws a bar on stderr for long inputs.
pub fn fuse_file(
    input: &Path,
    output: &Path,
    settings: FilterSettings,
    progress: bool,
) -> anyhow::Result<()> {
    let mut csv = CsvReader::open(input, &IMU_COLUMNS)?;
    let out_file = std::fs::File::create(output)
        .with_context(|| format!("{}: cannot create the output file", output.display()))?;
    let mut out = BufWriter::with_capacity(1 << 16, out_file);
    let write_err = || format!("{}: write failed (disk full?)", output.display());
    writeln!(out, "t,qw,qx,qy,qz").with_context(write_err)?;

    // A bar only for files big enough to take a noticeable time (~1 MB).
    let bar = (progress && csv.file_len() > 1 << 20).then(|| {
        let bar = indicatif::ProgressBar::new(csv.file_len());
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "fuse {bar:40} {percent:>3}% {elapsed} left {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar
    });

    let mut filter = OrientationFilter::new(settings);
    let mut previous_t = None;
    let mut rows: u64 = 0;
    loop {
        let sample = {
            let Some(rec) = csv.next_record()? else { break };
            let sample = read_imu_sample(&rec, 0)?;
            check_time_order(&rec, 0, previous_t, sample.t_s)?;
            sample
        };
        previous_t = Some(sample.t_s);
        let q = filter.update(&sample);
        let (w, x, y, z) = if q.w < 0.0 {
            (-q.w, -q.i, -q.j, -q.k)
        } else {
            (q.w, q.i, q.j, q.k)
        };
        writeln!(out, "{},{w:.9},{x:.9},{y:.9},{z:.9}", sample.t_s).with_context(write_err)?;
        rows += 1;
        if let Some(bar) = bar.as_ref().filter(|_| rows.is_multiple_of(4096)) {
            bar.set_position(csv.bytes_read());
        }
    }
    out.flush().with_context(write_err)?;
    if let Some(bar) = bar {
        bar.finish_and_clear();
    }
    if rows == 0 {
        anyhow::bail!("{}:2: no data rows after the header", input.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_on(text: &str) -> anyhow::Result<String> {
        let dir = tempfile::tempdir()?;
        let input = dir.path().join("imu.csv");
        let output = dir.path().join("orient.csv");
        std::fs::write(&input, text)?;
        fuse_file(&input, &output, FilterSettings::default(), false)?;
        Ok(std::fs::read_to_string(output)?)
    }

    const HEADER: &str = "t,gx,gy,gz,ax,ay,az,mx,my,mz\n";

    #[test]
    fn level_sensor_facing_north_gives_identity() {
        // Flat, x east, y north: field north and down (dip ~ 60 deg).
        let mut text = HEADER.to_string();
        for i in 0..50 {
            let t = i as f64 * 0.01;
            let mag = if i % 2 == 0 { "0,20,-35" } else { ",," };
            text.push_str(&format!("{t},0,0,0,0,0,9.81,{mag}\n"));
        }
        let out = run_on(&text).unwrap();
        let lines: Vec<&str> = out.lines().collect();
        assert_eq!(lines[0], "t,qw,qx,qy,qz");
        assert_eq!(lines.len(), 51);
        let last: Vec<f64> = lines[50].split(',').map(|s| s.parse().unwrap()).collect();
        assert!((last[0] - 0.49).abs() < 1e-12);
        assert!((last[1] - 1.0).abs() < 1e-6, "{:?}", last);
        assert!(
            last[2].abs() < 1e-3 && last[3].abs() < 1e-3 && last[4].abs() < 1e-3,
            "{:?}",
            last
        );
    }

    #[test]
    fn gzip_input_and_unreadable_files() {
        use std::io::Write as _;
        let dir = tempfile::tempdir().unwrap();
        let gz = dir.path().join("imu.csv.gz");
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        enc.write_all(HEADER.as_bytes()).unwrap();
        for i in 0..20 {
            writeln!(enc, "{},0,0,0,0,0,9.81,0,20,-35", i as f64 * 0.01).unwrap();
        }
        std::fs::write(&gz, enc.finish().unwrap()).unwrap();
        let out = dir.path().join("o.csv");
        fuse_file(&gz, &out, FilterSettings::default(), false).unwrap();
        assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 21);

        // Not gzip despite the name; invalid UTF-8; a missing file: one-line errors.
        let fake = dir.path().join("fake.csv.gz");
        std::fs::write(&fake, b"t,gx\n0,1\n").unwrap();
        let binary = dir.path().join("bin.csv");
        std::fs::write(&binary, [0xff, 0xfe, 0x00, 0x41]).unwrap();
        for p in [fake, binary, dir.path().join("missing.csv")] {
            let msg = format!(
                "{:#}",
                fuse_file(&p, &out, FilterSettings::default(), false).unwrap_err()
            );
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            assert!(msg.contains(&name), "{msg}");
            assert_eq!(msg.lines().count(), 1, "{msg}");
        }
    }

    #[test]
    fn bad_inputs_name_file_line_and_column() {
        let cases = [
            (
                "t,gx,gy,gz,ax,ay,az,mx,my\n0,0,0,0,0,0,9.8,1,2\n",
                "imu.csv:1",
                "'mz'",
            ),
            (
                "t,gx,gy,gz,ax,ay,az,mx,my,mz\n0,0,0,0,0,0,9.8,1,2,3\n0.1,0,x1,0,0,0,9.8,1,2,3\n",
                "imu.csv:3",
                "'gy'",
            ),
            (
                "t,gx,gy,gz,ax,ay,az,mx,my,mz\n0.2,0,0,0,0,0,9.8,,,\n0.1,0,0,0,0,0,9.8,,,\n",
                "imu.csv:3",
                "'t'",
            ),
            (
                "t,gx,gy,gz,ax,ay,az,mx,my,mz\n0,0,0,0,0,,9.8,,,\n",
                "imu.csv:2",
                "'ay'",
            ),
            (
                "t,gx,gy,gz,ax,ay,az,mx,my,mz\n0,0,0,0,0,0,9.8,1,,3\n",
                "imu.csv:2",
                "'my'",
            ),
            ("", "imu.csv:1", "header"),
        ];
        for (text, place, col) in cases {
            let msg = format!("{:#}", run_on(text).unwrap_err());
            assert!(msg.contains(place) && msg.contains(col), "{msg}");
            assert_eq!(msg.lines().count(), 1, "{msg}");
        }
    }
}
