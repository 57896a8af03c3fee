//! `telearm-agent angles`: offline joint angles from a four-sensor recording.

#[derive(clap::Args)]
pub struct AnglesArgs {
    /// Input recording CSV: t,segment,gx,gy,gz,ax,ay,az,mx,my,mz
    #[arg(long)]
    pub input: std::path::PathBuf,
    /// Output joint-angle CSV (degrees)
    #[arg(long)]
    pub output: std::path::PathBuf,
    /// Which arm carries the sensors
    #[arg(long, default_value = "right")]
    pub side: String,
}

pub fn run(_args: &AnglesArgs) -> anyhow::Result<()> {
    anyhow::bail!("angles is not implemented yet")
}
