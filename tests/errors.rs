//! Errors by concern: a resume refusal, an assembly inconsistency and a stopped stage are
//! errors of their own kind, named by what they are about (not a made-up path to write).

mod common;

use std::path::Path;
use std::process::Command;

use terrain_ao::assemble::assemble;
use terrain_ao::engine::{render_ao, NoProgress, RenderJob, ResumeMode};
use terrain_ao::Error;

#[test]
fn a_resume_refusal_names_the_output_it_cannot_resume() {
    let dir = tempfile::tempdir().expect("tempdir");
    let dem = common::dem_path("volcano.tif");
    let o = Command::new(common::bin())
        .current_dir(dir.path())
        .args([
            "ao".as_ref(),
            dem.as_os_str(),
            "out.tif".as_ref(),
            "--resume".as_ref(),
        ])
        .env("GDAL_PAM_ENABLED", "NO")
        .output()
        .expect("run terrain-ao");
    assert_eq!(o.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&o.stderr);
    let want = format!(
        "terrain-ao: error: rendering {} -> out.tif: cannot resume out.tif: no journal \
         out.tif.partial.journal to resume from\n",
        dem.display()
    );
    assert_eq!(stderr, want);

    // The library says so by kind.
    let mut job = RenderJob::new(&dem, dir.path().join("lib.tif"));
    job.resume = ResumeMode::Required;
    match render_ao(&job, &NoProgress) {
        Err(Error::Resume { output, reason }) => {
            assert_eq!(output, dir.path().join("lib.tif"));
            assert!(reason.starts_with("no journal "), "{reason}");
        }
        other => panic!("expected a resume refusal, got {other:?}"),
    }
}

#[test]
fn an_assembly_inconsistency_is_an_assembly_error_of_the_directory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let parts = dir.path().join("parts");
    std::fs::create_dir(&parts).unwrap();
    std::fs::write(
        parts.join("part-00000-of-00002.journal"),
        "terrain-ao journal\n",
    )
    .unwrap();
    let out = dir.path().join("o.tif");
    match assemble(&parts, &out, 1024, &NoProgress) {
        Err(Error::Assemble { dir, reason }) => {
            assert_eq!(dir, parts);
            assert_eq!(
                reason,
                "part-00000-of-00002.journal is not a terrain-ao journal"
            );
        }
        other => panic!("expected an assembly error, got {other:?}"),
    }
    assert!(!Path::new(&out).exists());
}
