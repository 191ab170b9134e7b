//! A real single-node Slurm cluster for a test: Debian's `munged`, `slurmctld` and
//! `slurmd`, started as root in the foreground in a temporary directory (its own munge
//! key and socket, its own ports, state and spool), and stopped by PID when dropped.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use super::proc::wait;

pub struct Cluster {
    pub dir: tempfile::TempDir,
    pub conf: PathBuf,
    daemons: Vec<(&'static str, Child)>,
}

/// Why a cluster cannot start here, if it cannot (not root, or no Slurm installed).
pub fn unavailable() -> Option<String> {
    let missing: Vec<&str> = [
        "munged",
        "mungekey",
        "slurmctld",
        "slurmd",
        "sbatch",
        "squeue",
        "scancel",
    ]
    .into_iter()
    .filter(|p| {
        !Command::new("sh")
            .args(["-c", &format!("command -v {p} || test -x /usr/sbin/{p}")])
            .stdout(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    })
    .collect();
    if !missing.is_empty() {
        return Some(format!(
            "{} not installed (apt-get install slurm-wlm munge)",
            missing.join(", ")
        ));
    }
    if unsafe { libc::geteuid() } != 0 {
        return Some("a test cluster's daemons run as root".into());
    }
    None
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn sbin(p: &str) -> String {
    let s = format!("/usr/sbin/{p}");
    if Path::new(&s).exists() {
        s
    } else {
        p.to_string()
    }
}

/// `slurm.conf` for one node named after this host, at 127.0.0.1.
pub fn conf_text(dir: &Path, ctld_port: u16, slurmd_port: u16) -> String {
    let host = String::from_utf8(Command::new("hostname").arg("-s").output().unwrap().stdout)
        .unwrap()
        .trim()
        .to_string();
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let d = dir.display();
    format!(
        "ClusterName=dacooptest
SlurmctldHost={host}(127.0.0.1)
SlurmUser=root
SlurmdUser=root
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={d}/munge/sock
StateSaveLocation={d}/state
SlurmdSpoolDir={d}/spool
SlurmctldPidFile={d}/slurmctld.pid
SlurmdPidFile={d}/slurmd.pid
SlurmctldLogFile={d}/slurmctld.log
SlurmdLogFile={d}/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MpiDefault=none
MessageTimeout=3
SchedulerParameters=sched_interval=1
NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
"
    )
}

impl Cluster {
    pub fn start() -> Cluster {
        let dir = tempfile::tempdir().expect("temp dir");
        let d = dir.path();
        for sub in ["state", "spool", "munge"] {
            std::fs::create_dir_all(d.join(sub)).unwrap();
        }
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(d.join("munge"), std::fs::Permissions::from_mode(0o700)).unwrap();
        let key = d.join("munge/munge.key");
        let ok = Command::new(sbin("mungekey"))
            .args(["-c", "-k"])
            .arg(&key)
            .status()
            .expect("mungekey");
        assert!(ok.success(), "mungekey failed");
        let conf = d.join("slurm.conf");
        std::fs::write(&conf, conf_text(d, free_port(), free_port())).unwrap();
        let mut c = Cluster {
            conf,
            daemons: Vec::new(),
            dir,
        };
        let d = c.dir.path().to_path_buf();
        let log = |name: &str| std::fs::File::create(d.join(format!("{name}.out"))).unwrap();
        let munged = Command::new(sbin("munged"))
            .arg("--foreground")
            .arg("--force")
            .arg(format!("--socket={}", d.join("munge/sock").display()))
            .arg(format!("--key-file={}", key.display()))
            .arg(format!("--pid-file={}", d.join("munge/pid").display()))
            .arg(format!("--log-file={}", d.join("munge/log").display()))
            .arg(format!("--seed-file={}", d.join("munge/seed").display()))
            .stdout(log("munged"))
            .stderr(log("munged.err"))
            .spawn()
            .expect("munged");
        c.daemons.push(("munged", munged));
        let sock = d.join("munge/sock");
        wait(Duration::from_secs(10), "munged's socket", || sock.exists());
        for (name, args) in [("slurmctld", vec!["-D", "-i"]), ("slurmd", vec!["-D"])] {
            let child = Command::new(sbin(name))
                .args(&args)
                .arg("-f")
                .arg(&c.conf)
                .env("SLURM_CONF", &c.conf)
                .stdout(log(name))
                .stderr(log(&format!("{name}.err")))
                .spawn()
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            c.daemons.push((name, child));
        }
        let conf = c.conf.clone();
        let mut last = String::new();
        wait(Duration::from_secs(60), "the node to come up idle", || {
            let out = Command::new("sinfo")
                .args(["-h", "-o", "%t"])
                .env("SLURM_CONF", &conf)
                .output()
                .unwrap();
            last = String::from_utf8_lossy(&out.stdout).into_owned();
            last.trim() == "idle"
        });
        c
    }

    /// A Slurm client command against this cluster.
    pub fn cmd(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    /// The controller's log, for a failure's message.
    pub fn logs(&self) -> String {
        let d = self.dir.path();
        ["slurmctld.log", "slurmd.log"]
            .iter()
            .map(|f| {
                let t = std::fs::read_to_string(d.join(f)).unwrap_or_default();
                let lines: Vec<&str> = t.lines().collect();
                format!(
                    "--- {f}\n{}",
                    lines[lines.len().saturating_sub(15)..].join("\n")
                )
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        // Daemons last-started first, each by its own PID.
        for (_, child) in self.daemons.iter_mut().rev() {
            let _ = Command::new("kill")
                .args(["-TERM", &child.id().to_string()])
                .status();
        }
        for (name, child) in self.daemons.iter_mut().rev() {
            let mut stopped = false;
            for _ in 0..100 {
                if child.try_wait().ok().flatten().is_some() {
                    stopped = true;
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            if !stopped {
                eprintln!("{name} ignored SIGTERM for 5 s; killing it");
                let _ = child.kill();
                let _ = child.wait();
            }
        }
    }
}
