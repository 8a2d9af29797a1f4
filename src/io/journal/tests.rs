use super::*;

fn manifest(radius: f64) -> Manifest {
    let mut params = toml::Table::new();
    params.insert("radius_cells".into(), toml::Value::Float(radius));
    params.insert("rays".into(), toml::Value::Integer(20));
    let mut product = toml::Table::new();
    product.insert("Ao".into(), toml::Value::Table(params));
    Manifest {
        format: FORMAT,
        tool_version: "0.1.0".into(),
        output: "/x/out.tif".into(),
        product,
        raster: RasterRead {
            band: 1,
            zfactor: 1.0,
            open_options: vec!["NUM_THREADS=2".into()],
            geotransform: [0.0, 30.0, 0.0, 100.0, 0.0, -30.0],
            projection_wkt: "LOCAL_CS[\"x\"]".into(),
        },
        plan: PlanRecord {
            raster_width: 100,
            raster_height: 80,
            window: [0, 0, 100, 80],
            block_size: 32,
            output_type: OutputType::Rgb {
                light: [255, 250, 240],
                shadow: [0, 10, 20],
            },
            cog: CogOptions {
                compression: crate::io::sink::Compression::Zstd,
                level: Some(3),
                block_size: 1024,
                overviews: crate::io::sink::Overviews::None,
                resampling: crate::io::sink::Resampling::Nearest,
            },
            staged: Staged::GeoTiff,
        },
        shard: Some(ShardRecord {
            index: 1,
            count: 3,
            first_block: 4,
            end_block: 8,
        }),
        inputs: vec![FileIdentity {
            path: "/x/tile\"A\".tif".into(),
            size: 1234,
            mtime: [1_700_000_000, 123_456_789],
            ctime: [1_700_000_001, 5],
            inode: u64::MAX.to_string(),
        }],
    }
}

#[test]
fn manifest_round_trips() {
    let m = manifest(30.0);
    let text = m.to_toml().unwrap();
    assert_eq!(Manifest::from_toml(&text).unwrap(), m);
    assert!(m.changes(&Manifest::from_toml(&text).unwrap()).is_empty());
}

#[test]
fn every_output_option_is_named_when_it_changes() {
    use crate::io::sink::{Compression, Overviews, Resampling};
    let a = manifest(30.0);
    let with = |f: &dyn Fn(&mut CogOptions)| {
        let mut b = manifest(30.0);
        f(&mut b.plan.cog);
        a.changes(&b)
    };
    assert_eq!(
        with(&|c| c.compression = Compression::Lzw),
        vec!["compress changed zstd -> lzw".to_string()]
    );
    assert_eq!(
        with(&|c| c.level = None),
        vec!["level changed 3 -> default".to_string()]
    );
    assert_eq!(
        with(&|c| c.block_size = 256),
        vec!["blocksize changed 1024 -> 256".to_string()]
    );
    assert_eq!(
        with(&|c| c.overviews = Overviews::Auto),
        vec!["overviews changed none -> auto".to_string()]
    );
    assert_eq!(
        with(&|c| c.resampling = Resampling::Average),
        vec!["resampling changed nearest -> average".to_string()]
    );
    let mut b = manifest(30.0);
    b.plan.staged = Staged::Tiles;
    assert_eq!(
        a.changes(&b),
        vec![
            "staging (which follows --memory, --block and --blocksize) changed staging \
             GeoTIFF -> tile store"
                .to_string()
        ]
    );
    assert_eq!(Manifest::from_toml(&b.to_toml().unwrap()).unwrap(), b);
    // A default level is left out of the TOML and reads back as the default.
    let mut m = manifest(30.0);
    m.plan.cog.level = None;
    let text = m.to_toml().unwrap();
    assert!(!text.contains("level"), "{text}");
    assert_eq!(Manifest::from_toml(&text).unwrap(), m);
}

#[test]
fn changes_are_named() {
    let (a, mut b) = (manifest(30.0), manifest(40.0));
    assert_eq!(a.changes(&b), vec!["radius changed 30 -> 40".to_string()]);
    b.inputs[0].size = 1;
    b.inputs[0].mtime[1] = 0;
    b.plan.block_size = 64;
    b.plan.output_type = OutputType::U8;
    let c = a.changes(&b);
    assert_eq!(c.len(), 4, "{c:?}");
    assert!(c.contains(
        &"output type changed rgb (light 255,250,240, shadow 0,10,20) -> u8".to_string()
    ));
    assert!(c.contains(&"input /x/tile\"A\".tif changed (size, mtime)".to_string()));
    assert_eq!(
        Manifest::describe_changes(&c),
        format!("{}; {}; and 2 more", c[0], c[1])
    );
    // The CRS, by its name and the length of its WKT.
    let mut d = manifest(30.0);
    d.raster.projection_wkt = "PROJCS[\"WGS 84 / UTM zone 31N\",GEOGCS[]]".into();
    assert_eq!(
        a.changes(&d),
        vec![
            "CRS changed \"x\" (13 bytes of WKT) -> \"WGS 84 / UTM zone 31N\" (40 bytes \
              of WKT)"
                .to_string()
        ]
    );
    d.raster.projection_wkt = "LOCAL_CS[\"x\"]".replace('[', "(");
    assert_eq!(
        a.changes(&d),
        vec!["CRS changed \"x\" (13 bytes of WKT): the WKT differs".to_string()]
    );
    d.raster.projection_wkt = String::new();
    assert_eq!(
        a.changes(&d),
        vec!["CRS changed \"x\" (13 bytes of WKT) -> 0 bytes of WKT".to_string()]
    );
}

#[test]
fn round_trip_and_mismatch() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("o.tif.partial.journal");
    assert_eq!(inspect(&p, &manifest(1.0)).unwrap(), Existing::None);
    let mut j = Journal::create(&p, &manifest(1.0)).unwrap();
    let tile = |c: usize, offset: u64| StoredTile {
        key: (0, c, 2),
        offset,
        len: 100,
        checksum: u64::MAX - offset,
    };
    j.record(&[(3, 30), (1, 10)], &[tile(0, 16), tile(1, 116)])
        .unwrap();
    j.record(&[(2, 0xabc)], &[]).unwrap();
    j.record(&[], &[tile(5, 216)]).unwrap();
    let tiles = vec![tile(0, 16), tile(1, 116), tile(5, 216)];
    let matches = Existing::Matches(vec![(1, 10), (2, 0xabc), (3, 30)], tiles.clone());
    assert_eq!(inspect(&p, &manifest(1.0)).unwrap(), matches);
    assert_eq!(
        inspect(&p, &manifest(2.0)).unwrap(),
        Existing::Differs(vec!["radius changed 1 -> 2".into()])
    );
    // A torn last line is ignored, a tile's too.
    let mut f = OpenOptions::new().append(true).open(&p).unwrap();
    f.write_all(b"done 4").unwrap();
    assert_eq!(inspect(&p, &manifest(1.0)).unwrap(), matches);
    let text = std::fs::read_to_string(&p).unwrap();
    let whole = text.trim_end_matches("done 4");
    std::fs::write(&p, format!("{whole}tile 0 1 2 3")).unwrap();
    assert_eq!(inspect(&p, &manifest(1.0)).unwrap(), matches);
    // A resume appends after the last whole line: the torn one goes (else the next record
    // would run into it and the journal no longer read).
    for torn in ["tile 0 1 2 3", "done 6 77f3ff7a1aa5"] {
        std::fs::write(&p, format!("{whole}{torn}")).unwrap();
        let mut j = Journal::append_to(&p).unwrap();
        j.record(&[(4, 40)], &[]).unwrap();
        drop(j);
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            format!("{whole}done 4 {:016x}\n", 40)
        );
        let Existing::Matches(done, _) = inspect(&p, &manifest(1.0)).unwrap() else {
            panic!("the resumed journal does not read");
        };
        assert_eq!(done, vec![(1, 10), (2, 0xabc), (3, 30), (4, 40)]);
    }
    // A journal that ends with its last line whole is kept as it is.
    std::fs::write(&p, whole).unwrap();
    drop(Journal::append_to(&p).unwrap());
    assert_eq!(std::fs::read_to_string(&p).unwrap(), whole);
    // A malformed complete tile line is not a journal this build reads.
    std::fs::write(&p, format!("{whole}tile 0 1 2 3 4\n")).unwrap();
    assert_eq!(inspect(&p, &manifest(1.0)).unwrap(), Existing::Corrupt);
    std::fs::write(&p, "garbage\n").unwrap();
    assert_eq!(inspect(&p, &manifest(1.0)).unwrap(), Existing::Corrupt);
    // Journals of formats 3 (the output options were the compression alone), 4 (no tile
    // lines) and 5 (no CRS) are not ones this build resumes, whatever their manifests.
    let mut j = Journal::create(&p, &manifest(1.0)).unwrap();
    j.record(&[(1, 10)], &[]).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    for older in [3, 4, 5] {
        std::fs::write(
            &p,
            text.replacen(MAGIC, &format!("terrain-ao journal {older}"), 1)
                .replacen(
                    &format!("format = {FORMAT}"),
                    &format!("format = {older}"),
                    1,
                ),
        )
        .unwrap();
        assert_eq!(inspect(&p, &manifest(1.0)).unwrap(), Existing::Corrupt);
    }
    // Nor is one of format 2 (an older terrain-ao still).
    std::fs::write(
        &p,
        "terrain-ao journal 2\nfingerprint 0123456789abcdef\ndescribe input a\ndone 0 1\n",
    )
    .unwrap();
    assert_eq!(inspect(&p, &manifest(1.0)).unwrap(), Existing::Corrupt);
}
