//! Output safety, shared by the render pipeline, `assemble` and the preview: nothing a run
//! writes may be a file it reads, a special file, or a file another run is writing.
//!
//! - **Identity** ([`identity`]): two paths name the same file when they reach the same
//!   inode (device + inode, through `./`, `..`, hard links and symlinks alike); a path with no
//!   file behind it yet is its canonical parent directory joined with its file name (a
//!   dangling symlink is followed to the name it would create).
//! - **What a run reads** ([`Reads`]): the DEM, every file in GDAL's file list of it (for a
//!   VRT its sources, recursively through sources that are VRTs themselves; side files such
//!   as `.aux.xml`, `.ovr`, world files), a recipe's mask rasters with their file lists, the
//!   part files `assemble` reads.
//! - **What a run writes** (a list of path and role): the output and every file created or
//!   deleted beside it (partial files, journal and its temporary, the finishing COG, `.aux.xml`
//!   side files, the lock, the preview and its temporary). [`check_writes`] refuses any of
//!   them that exists and is not a regular file, or that is a file read or another file
//!   written; this runs before anything is written.
//! - **The lock** ([`OutputLock`]): an exclusive `flock` on a lock file beside the output,
//!   held for the whole run and released by the kernel when the process ends, however it
//!   ends; so a killed run never blocks its resume, and a second run to the same output
//!   fails at once instead of mixing its blocks into the first one's files.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::{FileTypeExt, MetadataExt};
use std::path::{Path, PathBuf};

use gdal::{Dataset, DatasetOptions, GdalOpenFlags};

use crate::error::{Error, Result};

/// What a path names, for comparing files.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Identity {
    /// An existing file (symlinks followed).
    File {
        /// Device of the file system.
        dev: u64,
        /// Inode on it.
        ino: u64,
    },
    /// A file not there (yet): its canonical parent directory and file name.
    Absent(PathBuf),
}

/// The identity of `path`: its inode if it exists, else its canonical name.
pub fn identity(path: &Path) -> Identity {
    match std::fs::metadata(path) {
        Ok(m) => Identity::File {
            dev: m.dev(),
            ino: m.ino(),
        },
        Err(_) => Identity::Absent(canonical_absent(path)),
    }
}

/// The directory holding `path` ("." for a bare file name).
fn parent_of(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// The canonical name of a file that does not exist: a dangling symlink is followed (a write
/// creates its target), then the parent directory is canonicalised.
fn canonical_absent(path: &Path) -> PathBuf {
    let mut p = path.to_path_buf();
    // The kernel's own limit on symlinks followed in one lookup.
    for _ in 0..40 {
        match std::fs::read_link(&p) {
            Ok(target) if target.is_absolute() => p = target,
            Ok(target) => p = parent_of(&p).join(target),
            Err(_) => break,
        }
    }
    let absolute = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    match p.file_name() {
        Some(name) => match parent_of(&p).canonicalize() {
            Ok(dir) => dir.join(name),
            Err(_) => absolute(&p),
        },
        _ => absolute(&p),
    }
}

/// The files a run reads, each with what it is for the messages.
#[derive(Debug, Default)]
pub struct Reads {
    files: Vec<(Identity, String)>,
}

impl Reads {
    /// Adds one file, described as `what` ("the part file parts/part-00000-of-00004.tif
    /// that assemble reads").
    pub fn add(&mut self, path: &Path, what: String) {
        self.files.push((identity(path), what));
    }

    /// Adds the raster `path`, described as `role` ("the input DEM"), and every file GDAL
    /// reads for it.
    pub fn add_raster(&mut self, path: &Path, role: &str) {
        let own = identity(path);
        self.files
            .push((own.clone(), format!("the {role} {}", path.display())));
        for f in gdal_file_list(path) {
            let id = identity(&f);
            if id != own {
                self.files.push((
                    id,
                    format!(
                        "{}, a file GDAL reads for the {role} {}",
                        f.display(),
                        path.display()
                    ),
                ));
            }
        }
    }

    /// What `id` is among the files read, if it is one.
    fn find(&self, id: &Identity) -> Option<&str> {
        self.files
            .iter()
            .find(|(f, _)| f == id)
            .map(|(_, what)| what.as_str())
    }
}

/// Deepest chain of VRTs followed: a VRT that lists itself through others stops here.
const MAX_VRT_DEPTH: usize = 16;

/// Every file GDAL reads for the raster `path` (GDALGetFileList), with the file lists of the
/// sources that are VRTs themselves (GDAL lists a VRT's sources, not theirs). Nothing for a
/// path GDAL cannot open: then it is not read either.
pub fn gdal_file_list(path: &Path) -> Vec<PathBuf> {
    let mut all: Vec<PathBuf> = Vec::new();
    let mut seen = vec![identity(path)];
    let mut todo = vec![(path.to_path_buf(), 0usize)];
    while let Some((p, depth)) = todo.pop() {
        for f in file_list_of(&p) {
            let id = identity(&f);
            if seen.contains(&id) {
                continue;
            }
            seen.push(id);
            if depth < MAX_VRT_DEPTH && looks_like_vrt(&f) {
                todo.push((f.clone(), depth + 1));
            }
            all.push(f);
        }
    }
    all
}

/// GDAL's file list of one dataset.
fn file_list_of(path: &Path) -> Vec<PathBuf> {
    let options = DatasetOptions {
        open_flags: GdalOpenFlags::GDAL_OF_RASTER | GdalOpenFlags::GDAL_OF_READONLY,
        ..Default::default()
    };
    let Ok(ds) = Dataset::open_ex(path, options) else {
        // Not read as a raster then; its open's messages must not turn up in a later error.
        let _ = super::take_gdal_errors();
        return Vec::new();
    };
    let mut files = Vec::new();
    // SAFETY: `ds` is an open dataset for the whole block; GDALGetFileList returns a
    // NULL-terminated array of NUL-terminated strings (or NULL) that the caller owns and
    // frees with CSLDestroy, after copying every string.
    unsafe {
        let list = gdal_sys::GDALGetFileList(ds.c_dataset());
        if !list.is_null() {
            let mut i = 0;
            loop {
                let s = *list.add(i);
                if s.is_null() {
                    break;
                }
                let bytes = std::ffi::CStr::from_ptr(s).to_bytes();
                files.push(PathBuf::from(std::ffi::OsStr::from_bytes(bytes)));
                i += 1;
            }
            gdal_sys::CSLDestroy(list);
        }
    }
    files
}

/// Whether `path` is a VRT (by name, or by its first bytes for VRTs named otherwise).
fn looks_like_vrt(path: &Path) -> bool {
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("vrt"))
    {
        return true;
    }
    if !std::fs::metadata(path).is_ok_and(|m| m.is_file()) {
        return false;
    }
    let mut head = [0u8; 64];
    let n = File::open(path)
        .and_then(|mut f| f.read(&mut head))
        .unwrap_or(0);
    let text = String::from_utf8_lossy(&head[..n]);
    text.trim_start().starts_with("<VRTDataset")
}

/// What kind of non-regular file `m` is, or `None` for a regular file.
fn special_kind(m: &std::fs::Metadata) -> Option<&'static str> {
    let t = m.file_type();
    if t.is_file() {
        None
    } else if t.is_dir() {
        Some("directory")
    } else if t.is_fifo() {
        Some("FIFO")
    } else if t.is_socket() {
        Some("socket")
    } else if t.is_char_device() {
        Some("character device")
    } else if t.is_block_device() {
        Some("block device")
    } else {
        Some("special file")
    }
}

/// Refuses `path` (the `what` of the run) unless it is absent or a regular file (symlinks
/// followed: what a write would reach).
pub fn check_regular_or_absent(path: &Path, what: &'static str) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(m) => match special_kind(&m) {
            Some(kind) => Err(Error::NotRegularFile {
                what,
                path: path.to_path_buf(),
                kind,
            }),
            None => Ok(()),
        },
        Err(_) => Ok(()),
    }
}

/// Refuses `path` (the `what` of the run) unless its name ends in one of `endings` (compared
/// without regard to case), e.g. `[".tif", ".tiff"]`.
pub fn check_ending(
    path: &Path,
    what: &'static str,
    endings: &[&str],
    expected: &'static str,
    why: &'static str,
) -> Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    let ok = endings
        .iter()
        .any(|e| name.len() > e.len() && name.ends_with(&e.to_lowercase()));
    if ok {
        Ok(())
    } else {
        Err(Error::OutputExtension {
            what,
            path: path.to_path_buf(),
            expected,
            why,
        })
    }
}

/// Refuses a COG output named otherwise than `.tif`/`.tiff` (GDAL would take another name for
/// another format, and readers would too).
pub fn check_cog_name(path: &Path) -> Result<()> {
    check_ending(
        path,
        "output",
        &[".tif", ".tiff"],
        ".tif or .tiff",
        "terrain-ao writes a Cloud-Optimized GeoTIFF",
    )
}

/// Refuses a preview named otherwise than `.png`.
pub fn check_png_name(path: &Path) -> Result<()> {
    check_ending(path, "preview", &[".png"], ".png", "the preview is a PNG")
}

/// The `.aux.xml` side file GDAL may write or read beside `path`.
pub fn aux_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".aux.xml");
    PathBuf::from(s)
}

/// Checks the files a run writes (`writes`: path and role, the output first) before anything
/// is written: each must be absent or a regular file, none may be a file in `reads`, and no
/// two may be the same file. `choose` names what to rename in the message ("output").
pub fn check_writes(
    writes: &[(PathBuf, &'static str)],
    reads: &Reads,
    choose: &'static str,
) -> Result<()> {
    for (path, what) in writes {
        check_regular_or_absent(path, what)?;
    }
    let ids: Vec<Identity> = writes.iter().map(|(p, _)| identity(p)).collect();
    for (i, ((path, what), id)) in writes.iter().zip(&ids).enumerate() {
        let same = |other: String| Error::SameFile {
            what,
            path: path.clone(),
            other,
            choose,
        };
        if let Some(other) = reads.find(id) {
            return Err(same(other.to_string()));
        }
        if let Some(j) = ids[..i].iter().position(|e| e == id) {
            let (p, w) = &writes[j];
            return Err(same(format!("the {w} {}", p.display())));
        }
    }
    Ok(())
}

/// An exclusive lock on an output, held until dropped (or the process ends): a lock file
/// holding the holder's pid, removed on drop.
#[derive(Debug)]
pub struct OutputLock {
    path: PathBuf,
    file: File,
}

/// How often to retry when the lock file is replaced between opening and locking it.
const LOCK_ATTEMPTS: usize = 16;

impl OutputLock {
    /// Takes the lock file `path` for `output`, or fails at once with [`Error::Locked`]
    /// naming the holder's pid when another process holds it.
    pub fn acquire(path: &Path, output: &Path) -> Result<Self> {
        let io = |cause| Error::Io {
            path: path.to_path_buf(),
            cause,
        };
        for _ in 0..LOCK_ATTEMPTS {
            check_regular_or_absent(path, "lock file")?;
            // Never truncated on open: a holder's pid stays readable for the message.
            let file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(path)
                .map_err(io)?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    return Err(Error::Locked {
                        output: output.to_path_buf(),
                        pid: read_pid(path),
                    })
                }
                Err(std::fs::TryLockError::Error(cause)) => return Err(io(cause)),
            }
            // A holder that finished unlinks the file it locked: the inode locked here may
            // no longer be the one the path names (someone else may lock that one now).
            let locked = file.metadata().map_err(io)?;
            let named = std::fs::metadata(path).ok();
            if !named.is_some_and(|n| n.dev() == locked.dev() && n.ino() == locked.ino()) {
                continue;
            }
            let mut file = file;
            file.set_len(0).map_err(io)?;
            file.write_all(format!("{}\n", std::process::id()).as_bytes())
                .map_err(io)?;
            return Ok(Self {
                path: path.to_path_buf(),
                file,
            });
        }
        Err(Error::Io {
            path: path.to_path_buf(),
            cause: std::io::Error::other("the lock file kept being replaced while locking it"),
        })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        // Unlink while still holding the lock, and only the inode locked here.
        let ours = self.file.metadata().ok();
        let named = std::fs::metadata(&self.path).ok();
        if let (Some(a), Some(b)) = (ours, named) {
            if a.dev() == b.dev() && a.ino() == b.ino() {
                let _ = std::fs::remove_file(&self.path);
            }
        }
    }
}

/// The pid a lock holder wrote into `path`, if readable.
fn read_pid(path: &Path) -> Option<u32> {
    std::fs::read_to_string(path).ok()?.trim().parse().ok()
}

/// A file this run created, removed on drop unless [`Created::keep`] is called: the cleanup
/// of a failed run. Only the inode created is removed, never a file put there since: the file
/// is held open, so its inode number cannot be reused for another file meanwhile.
#[derive(Debug)]
pub struct Created {
    path: PathBuf,
    file: Option<File>,
}

impl Created {
    /// Records the file just created at `path`.
    pub fn new(path: &Path) -> Self {
        Self {
            path: path.to_path_buf(),
            file: File::open(path).ok(),
        }
    }

    /// The run succeeded: leave the file (or whatever became of it).
    pub fn keep(mut self) {
        self.file = None;
    }
}

impl Drop for Created {
    fn drop(&mut self) {
        let Some(file) = self.file.take() else {
            return;
        };
        let ours = file.metadata().ok();
        let named = std::fs::metadata(&self.path).ok();
        if let (Some(a), Some(b)) = (ours, named) {
            if a.dev() == b.dev() && a.ino() == b.ino() {
                let _ = std::fs::remove_file(&self.path);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_sees_through_names_links_and_absent_files() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let a = d.join("a.tif");
        std::fs::write(&a, b"x").unwrap();
        std::fs::create_dir(d.join("sub")).unwrap();
        std::fs::hard_link(&a, d.join("hard.tif")).unwrap();
        std::os::unix::fs::symlink("a.tif", d.join("soft.tif")).unwrap();
        std::os::unix::fs::symlink("new.tif", d.join("dangling.tif")).unwrap();
        let id = identity(&a);
        assert!(matches!(id, Identity::File { .. }));
        for same in ["hard.tif", "soft.tif", "sub/../a.tif", "./a.tif"] {
            assert_eq!(identity(&d.join(same)), id, "{same}");
        }
        std::fs::write(d.join("b.tif"), b"x").unwrap();
        assert_ne!(identity(&d.join("b.tif")), id);
        // Absent files: the same name however it is spelt; a dangling link is its target.
        let new = identity(&d.join("new.tif"));
        assert!(matches!(new, Identity::Absent(_)));
        assert_eq!(identity(&d.join("sub/../new.tif")), new);
        assert_eq!(identity(&d.join("dangling.tif")), new);
        assert_ne!(identity(&d.join("other.tif")), new);
    }

    #[test]
    fn check_writes_refuses_reads_special_files_and_twice_written_files() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let dem = d.join("dem.tif");
        std::fs::write(&dem, b"x").unwrap();
        let mut reads = Reads::default();
        reads.add(&dem, format!("the input DEM {}", dem.display()));
        let out = d.join("out.tif");
        let ok = [(out.clone(), "output"), (d.join("out.tif.x"), "side file")];
        assert!(check_writes(&ok, &reads, "output").is_ok());
        match check_writes(
            &[(out.clone(), "output"), (dem.clone(), "journal")],
            &reads,
            "output",
        ) {
            Err(Error::SameFile { what, other, .. }) => {
                assert_eq!(what, "journal");
                assert!(other.starts_with("the input DEM"), "{other}");
            }
            other => panic!("{other:?}"),
        }
        let twice = [(out.clone(), "output"), (d.join("./out.tif"), "preview")];
        match check_writes(&twice, &reads, "output") {
            Err(e @ Error::SameFile { .. }) => assert_eq!(
                e.to_string(),
                format!(
                    "the preview {}/./out.tif is the output {}; choose another output name",
                    d.display(),
                    out.display()
                )
            ),
            other => panic!("{other:?}"),
        }
        let _sock = std::os::unix::net::UnixListener::bind(d.join("s.tif")).unwrap();
        for (path, kind) in [
            (d.join("s.tif"), "socket"),
            (PathBuf::from("/dev/null"), "character device"),
            (d.to_path_buf(), "directory"),
        ] {
            match check_writes(&[(path.clone(), "output")], &reads, "output") {
                Err(Error::NotRegularFile { kind: k, .. }) => assert_eq!(k, kind, "{path:?}"),
                other => panic!("{path:?}: {other:?}"),
            }
        }
    }

    #[test]
    fn endings_are_compared_without_case_and_need_a_name() {
        for ok in ["a.tif", "B.TIFF", "dir.png/c.Tif"] {
            assert!(check_cog_name(Path::new(ok)).is_ok(), "{ok}");
        }
        for bad in ["a.png", "a.tif.bak", ".tif", "a", "a.tif/"] {
            let bad_ok = bad == "a.tif/"; // Path drops a trailing slash: a.tif
            assert_eq!(check_cog_name(Path::new(bad)).is_ok(), bad_ok, "{bad}");
        }
        assert!(check_png_name(Path::new("p.PNG")).is_ok());
        assert!(check_png_name(Path::new("p.tif")).is_err());
    }

    #[test]
    fn the_lock_is_exclusive_names_its_holder_and_goes_when_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let lock_path = dir.path().join("out.tif.partial.lock");
        let out = dir.path().join("out.tif");
        let held = OutputLock::acquire(&lock_path, &out).unwrap();
        assert_eq!(
            std::fs::read_to_string(&lock_path).unwrap().trim(),
            std::process::id().to_string()
        );
        // A second open file description is refused, even in the same process.
        match OutputLock::acquire(&lock_path, &out) {
            Err(e @ Error::Locked { .. }) => assert_eq!(
                e.to_string(),
                format!(
                    "another terrain-ao render is writing {} (pid {})",
                    out.display(),
                    std::process::id()
                )
            ),
            other => panic!("{other:?}"),
        }
        drop(held);
        assert!(!lock_path.exists());
        // A stale file (a killed holder's) does not block.
        std::fs::write(&lock_path, b"999999999\n").unwrap();
        let again = OutputLock::acquire(&lock_path, &out).unwrap();
        drop(again);
        assert!(!lock_path.exists());
    }

    #[test]
    fn a_holder_whose_file_was_replaced_leaves_the_new_holders_file() {
        // The first holder's file is unlinked and a second run creates and locks a new one:
        // a third is refused, and the first holder's drop removes nothing of the second's.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.lock");
        let out = dir.path().join("out.tif");
        let first = OutputLock::acquire(&path, &out).unwrap();
        std::fs::remove_file(&path).unwrap();
        let second = OutputLock::acquire(&path, &out).unwrap();
        assert!(matches!(
            OutputLock::acquire(&path, &out),
            Err(Error::Locked { .. })
        ));
        // The first holder's drop must not remove the second one's file.
        drop(first);
        assert!(path.exists());
        drop(second);
        assert!(!path.exists());
    }

    #[test]
    fn created_files_are_removed_unless_kept_and_only_their_own_inode() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.partial.tif");
        std::fs::write(&p, b"1").unwrap();
        drop(Created::new(&p));
        assert!(!p.exists());
        std::fs::write(&p, b"1").unwrap();
        Created::new(&p).keep();
        assert!(p.exists());
        let c = Created::new(&p);
        std::fs::remove_file(&p).unwrap();
        std::fs::write(dir.path().join("other"), b"2").unwrap();
        std::fs::rename(dir.path().join("other"), &p).unwrap();
        drop(c);
        assert!(p.exists(), "a file put there since was removed");
    }

    #[test]
    fn the_file_list_follows_vrt_sources_into_vrts() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let tile = |name: &str, x: f64| {
            let drv = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
            let mut ds = drv
                .create_with_band_type::<u8, _>(d.join(name), 4, 4, 1)
                .unwrap();
            ds.set_geo_transform(&[x, 1.0, 0.0, 4.0, 0.0, -1.0])
                .unwrap();
        };
        tile("a.tif", 0.0);
        tile("b.tif", 4.0);
        let vrt = |name: &str, sources: &[&str]| {
            let mut xml = String::from(
                "<VRTDataset rasterXSize=\"8\" rasterYSize=\"4\"><GeoTransform>0,1,0,4,0,-1\
                 </GeoTransform><VRTRasterBand dataType=\"Byte\" band=\"1\">",
            );
            for (i, s) in sources.iter().enumerate() {
                xml.push_str(&format!(
                    "<SimpleSource><SourceFilename relativeToVRT=\"1\">{s}</SourceFilename>\
                     <SourceBand>1</SourceBand><SrcRect xOff=\"0\" yOff=\"0\" xSize=\"4\" \
                     ySize=\"4\"/><DstRect xOff=\"{}\" yOff=\"0\" xSize=\"4\" ySize=\"4\"/>\
                     </SimpleSource>",
                    4 * i
                ));
            }
            xml.push_str("</VRTRasterBand></VRTDataset>");
            std::fs::write(d.join(name), xml).unwrap();
        };
        vrt("inner.vrt", &["a.tif", "b.tif"]);
        // Named like a GeoTIFF, found by its content.
        vrt("outer.xml", &["inner.vrt"]);
        vrt("top.vrt", &["outer.xml"]);
        let ids: Vec<Identity> = gdal_file_list(&d.join("top.vrt"))
            .iter()
            .map(|p| identity(p))
            .collect();
        for f in ["outer.xml", "inner.vrt", "a.tif", "b.tif"] {
            assert!(ids.contains(&identity(&d.join(f))), "{f} not listed");
        }
        assert!(gdal_file_list(&d.join("none.tif")).is_empty());
    }
}
