//! `telearm-agent fuse`: offline orientation estimation for one sensor.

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

pub fn run(_args: &FuseArgs) -> anyhow::Result<()> {
    anyhow::bail!("fuse is not implemented yet")
}
