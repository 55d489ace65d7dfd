//! An env's whole state as a value (`EnvState`) and as an opaque, versioned blob: what `Env::save_state`
//! returns and `Env::restore_state` takes, so a client can branch an episode (try several
//! continuations from one state) without replaying its prefix. Owns the blob's layout and its
//! checks; knows nothing of MuJoCo's data or of the env's other parts (`env::snapshot` fills
//! and reads the value).
//!
//! The blob, little-endian throughout:
//!
//! | bytes | what |
//! |---|---|
//! | 0..8 | magic `HCGSTATE` |
//! | 8..12 | format version (`FORMAT_VERSION`, u32) |
//! | 12..20 | compatibility key (`compat_key` of the pool's env options, u64) |
//! | 20..28 | payload length in bytes (u64) |
//! | 28..36 | checksum: FNV-1a 64 of bytes 0..28 and the payload |
//! | 36.. | the payload (`EnvState`, field by field, each list preceded by its length) |
//!
//! Decoding checks, in order: length, magic, version, payload length, checksum, then every
//! field (counts against the bytes left before anything is allocated, enum codes, finite
//! numbers); the compatibility key is checked last, against the env it is restored into. Any
//! failure is a `StateError`, never a panic.

use crate::cloud::CloudState;
use crate::config::EnvConfig;
use crate::episode::{StepInfo, Termination};
pub use crate::error::StateError;

/// The blob's first 8 bytes.
pub const MAGIC: &[u8; 8] = b"HCGSTATE";
/// The layout this build writes and reads; any other is refused.
pub const FORMAT_VERSION: u32 = 1;
/// Header bytes before the payload.
pub const HEADER_BYTES: usize = 36;
/// Most values each of a state's MuJoCo lists may hold (a scene's integration state is a few
/// hundred; saving a larger one fails, decoding one refuses it).
pub const MAX_STATE_VALUES: usize = 2048;

/// The largest blob an env of these options saves: the bound of what SaveState replies and
/// RestoreState takes per env.
pub fn max_blob_bytes(cfg: &EnvConfig) -> usize {
    let reservoir = crate::cloud::CloudConfig {
        num_points: cfg.num_points,
        max_target_points: cfg.max_target_points,
        first_frame_points: cfg.first_frame_points,
        frame_points: cfg.frame_points,
    }
    .reservoir();
    HEADER_BYTES + 256 + 3 * (8 + 8 * MAX_STATE_VALUES) + 2 * (8 + 12 * reservoir)
}

/// Counts that identify the compiled scene a state belongs to, checked after the scene is
/// rebuilt from its seed (a scene that rebuilt differently would take the state wrongly).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneFingerprint {
    pub nq: u32,
    pub nv: u32,
    pub na: u32,
    pub nu: u32,
    pub nbody: u32,
    pub ngeom: u32,
    /// Where the target settled when the scene was built (bit for bit).
    pub target_rest_z_m: f64,
}

/// Everything an env's next steps read, as saved between two steps.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvState {
    /// `compat_key` of the env's options.
    pub compat_key: u64,
    pub scene_seed: u64,
    /// The env's episode counter (reported in `StepInfo::episode`).
    pub episode: u64,
    /// Steps taken this episode.
    pub t: u32,
    pub done: bool,
    pub scene: SceneFingerprint,
    /// The observation generator's state before the last observation was drawn (restoring
    /// draws it again, which leaves the generator where the original's is).
    pub obs_rng_before_observe: [u64; 4],
    /// The last step's (or reset's) info.
    pub info: StepInfo,
    /// MuJoCo's integration state now (`env::sim::STATE_SPEC`).
    pub physics: Vec<f64>,
    /// MuJoCo's integration state at which the derived quantities were last computed.
    pub physics_at_forward: Vec<f64>,
    /// The IK scratch data's positions (its Jacobians read them).
    pub scratch_qpos: Vec<f64>,
    pub cloud: CloudState,
}

/// The key a state carries and an env checks: every env option but `grouping` (groups are
/// recomputed from the restored points), the core's version and MuJoCo's.
pub fn compat_key(cfg: &EnvConfig) -> u64 {
    let mut keyed = cfg.clone();
    keyed.grouping = None;
    let options = serde_json::to_string(&keyed).unwrap_or_default();
    // SAFETY: mj_version takes nothing and returns an int.
    let mujoco = unsafe { mujoco_rs::mujoco_c::mj_version() };
    let text = format!(
        "hcg-core {} mujoco {mujoco} {options}",
        env!("CARGO_PKG_VERSION")
    );
    fnv1a(FNV_OFFSET, text.as_bytes())
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

fn fnv1a(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl EnvState {
    /// The blob: header and payload.
    pub fn encode(&self) -> Vec<u8> {
        let mut p = Writer(Vec::with_capacity(self.encoded_payload_hint()));
        p.u64(self.scene_seed);
        p.u64(self.episode);
        p.u32(self.t);
        p.u8(self.done as u8);
        let s = &self.scene;
        for v in [s.nq, s.nv, s.na, s.nu, s.nbody, s.ngeom] {
            p.u32(v);
        }
        p.f64(s.target_rest_z_m);
        for v in self.obs_rng_before_observe {
            p.u64(v);
        }
        write_info(&mut p, &self.info);
        for list in [&self.physics, &self.physics_at_forward, &self.scratch_qpos] {
            p.u64(list.len() as u64);
            list.iter().for_each(|&v| p.f64(v));
        }
        let c = &self.cloud;
        p.u64(c.target_seen);
        p.u64(c.obstacle_seen);
        p.u64(c.frames);
        for points in [&c.target_world, &c.obstacle_world] {
            p.u64(points.len() as u64);
            points.iter().flatten().for_each(|&v| p.f32(v));
        }
        let payload = p.0;
        let mut blob = Vec::with_capacity(HEADER_BYTES + payload.len());
        blob.extend_from_slice(MAGIC);
        blob.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        blob.extend_from_slice(&self.compat_key.to_le_bytes());
        blob.extend_from_slice(&(payload.len() as u64).to_le_bytes());
        let sum = fnv1a(fnv1a(FNV_OFFSET, &blob[..28]), &payload);
        blob.extend_from_slice(&sum.to_le_bytes());
        blob.extend_from_slice(&payload);
        blob
    }

    fn encoded_payload_hint(&self) -> usize {
        256 + 8 * (self.physics.len() + self.physics_at_forward.len() + self.scratch_qpos.len())
            + 12 * (self.cloud.target_world.len() + self.cloud.obstacle_world.len())
    }

    /// Reads a blob `encode` wrote (any build of the same format version); the compatibility
    /// key is read, not checked (`check_compatible`).
    pub fn decode(blob: &[u8]) -> Result<Self, StateError> {
        if blob.len() < 12 {
            if blob.len() < 8 || &blob[..8] != MAGIC {
                return Err(StateError::BadMagic);
            }
            return Err(StateError::Truncated {
                got: blob.len(),
                want: HEADER_BYTES,
            });
        }
        if &blob[..8] != MAGIC {
            return Err(StateError::BadMagic);
        }
        let version = u32::from_le_bytes(blob[8..12].try_into().expect("4 bytes"));
        if version != FORMAT_VERSION {
            return Err(StateError::Version {
                found: version,
                reads: FORMAT_VERSION,
            });
        }
        if blob.len() < HEADER_BYTES {
            return Err(StateError::Truncated {
                got: blob.len(),
                want: HEADER_BYTES,
            });
        }
        let word = |at: usize| u64::from_le_bytes(blob[at..at + 8].try_into().expect("8 bytes"));
        let compat_key = word(12);
        let payload_len = word(20);
        let want = (HEADER_BYTES as u64).saturating_add(payload_len);
        if blob.len() as u64 != want {
            return Err(StateError::Truncated {
                got: blob.len(),
                want: usize::try_from(want).unwrap_or(usize::MAX),
            });
        }
        let payload = &blob[HEADER_BYTES..];
        if fnv1a(fnv1a(FNV_OFFSET, &blob[..28]), payload) != word(28) {
            return Err(StateError::Corrupted);
        }
        let mut r = Reader { bytes: payload };
        let scene_seed = r.u64()?;
        let episode = r.u64()?;
        let t = r.u32()?;
        let done = r.flag("done")?;
        let mut counts = [0u32; 6];
        for c in &mut counts {
            *c = r.u32()?;
        }
        let [nq, nv, na, nu, nbody, ngeom] = counts;
        let scene = SceneFingerprint {
            nq,
            nv,
            na,
            nu,
            nbody,
            ngeom,
            target_rest_z_m: r.f64()?,
        };
        let mut obs_rng_before_observe = [0u64; 4];
        for v in &mut obs_rng_before_observe {
            *v = r.u64()?;
        }
        let info = read_info(&mut r)?;
        let physics = r.f64s("physics")?;
        let physics_at_forward = r.f64s("physics_at_forward")?;
        let scratch_qpos = r.f64s("scratch_qpos")?;
        let target_seen = r.u64()?;
        let obstacle_seen = r.u64()?;
        let frames = r.u64()?;
        let target_world = r.points("target cloud")?;
        let obstacle_world = r.points("obstacle cloud")?;
        if !r.bytes.is_empty() {
            return Err(StateError::Malformed(format!(
                "{} bytes after the last field",
                r.bytes.len()
            )));
        }
        for (name, list) in [
            ("physics", &physics),
            ("physics_at_forward", &physics_at_forward),
            ("scratch_qpos", &scratch_qpos),
        ] {
            if list.iter().any(|v| !v.is_finite()) {
                return Err(StateError::Malformed(format!(
                    "{name} holds a non-finite value"
                )));
            }
        }
        Ok(Self {
            compat_key,
            scene_seed,
            episode,
            t,
            done,
            scene,
            obs_rng_before_observe,
            info,
            physics,
            physics_at_forward,
            scratch_qpos,
            cloud: CloudState {
                target_world,
                obstacle_world,
                target_seen,
                obstacle_seen,
                frames,
            },
        })
    }

    /// Refuses a state saved under other options than `cfg` (or by another server build).
    pub fn check_compatible(&self, cfg: &EnvConfig) -> Result<(), StateError> {
        let key = compat_key(cfg);
        if self.compat_key != key {
            return Err(StateError::Incompatible(format!(
                "its compatibility key is {:016x}, this pool's {key:016x} (num_points, \
                 image_size, object set, horizon or another env option differs)",
                self.compat_key
            )));
        }
        Ok(())
    }
}

const TERMINATIONS: [Termination; 6] = [
    Termination::Success,
    Termination::Collision,
    Termination::Dropped,
    Termination::Timeout,
    Termination::FailedGrasp,
    Termination::Unstable,
];

fn write_info(p: &mut Writer, info: &StepInfo) {
    p.f32(info.reward);
    p.u8(info.done as u8);
    p.u8(info.success as u8);
    p.u8(info.collision as u8);
    p.f32(info.lifted_m);
    p.u32(info.target_pixels);
    p.u32(info.fresh_target_points);
    p.u8(info.grasp_attempted as u8);
    p.u8(info.termination.map_or(0, |t| {
        1 + TERMINATIONS.iter().position(|&k| k == t).unwrap_or(0) as u8
    }));
    p.u32(info.step);
    p.u64(info.episode);
    p.u64(info.scene_seed);
    p.u32(info.num_obstacles);
}

fn read_info(r: &mut Reader) -> Result<StepInfo, StateError> {
    let reward = r.f32()?;
    let done = r.flag("info.done")?;
    let success = r.flag("info.success")?;
    let collision = r.flag("info.collision")?;
    let lifted_m = r.f32()?;
    let target_pixels = r.u32()?;
    let fresh_target_points = r.u32()?;
    let grasp_attempted = r.flag("info.grasp_attempted")?;
    let termination = match r.u8()? {
        0 => None,
        k @ 1..=6 => Some(TERMINATIONS[k as usize - 1]),
        k => {
            return Err(StateError::Malformed(format!(
                "info.termination code {k} (0..6)"
            )));
        }
    };
    if !reward.is_finite() || !lifted_m.is_finite() {
        return Err(StateError::Malformed(
            "info.reward or info.lifted_m is not finite".into(),
        ));
    }
    Ok(StepInfo {
        reward,
        done,
        success,
        collision,
        lifted_m,
        target_pixels,
        fresh_target_points,
        grasp_attempted,
        termination,
        step: r.u32()?,
        episode: r.u64()?,
        scene_seed: r.u64()?,
        num_obstacles: r.u32()?,
    })
}

struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], StateError> {
        if self.bytes.len() < N {
            return Err(StateError::Malformed(
                "the payload ends inside a field".into(),
            ));
        }
        let (head, rest) = self.bytes.split_at(N);
        self.bytes = rest;
        Ok(head.try_into().expect("N bytes"))
    }
    fn u8(&mut self) -> Result<u8, StateError> {
        Ok(self.take::<1>()?[0])
    }
    fn flag(&mut self, name: &str) -> Result<bool, StateError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(StateError::Malformed(format!("{name} is {v}, not 0 or 1"))),
        }
    }
    fn u32(&mut self) -> Result<u32, StateError> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    fn u64(&mut self) -> Result<u64, StateError> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    fn f32(&mut self) -> Result<f32, StateError> {
        Ok(f32::from_le_bytes(self.take()?))
    }
    fn f64(&mut self) -> Result<f64, StateError> {
        Ok(f64::from_le_bytes(self.take()?))
    }
    /// A length, checked against the bytes left (`item_bytes` each) before any allocation.
    fn count(&mut self, name: &str, item_bytes: usize) -> Result<usize, StateError> {
        let n = self.u64()?;
        if n > (self.bytes.len() / item_bytes) as u64 {
            return Err(StateError::Malformed(format!(
                "{name} claims {n} values, more than the payload holds"
            )));
        }
        Ok(n as usize)
    }
    fn f64s(&mut self, name: &str) -> Result<Vec<f64>, StateError> {
        let n = self.count(name, 8)?;
        if n > MAX_STATE_VALUES {
            return Err(StateError::Malformed(format!(
                "{name} holds {n} values, more than {MAX_STATE_VALUES}"
            )));
        }
        (0..n).map(|_| self.f64()).collect()
    }
    fn points(&mut self, name: &str) -> Result<Vec<[f32; 3]>, StateError> {
        let n = self.count(name, 12)?;
        (0..n)
            .map(|_| Ok([self.f32()?, self.f32()?, self.f32()?]))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> EnvState {
        EnvState {
            compat_key: compat_key(&EnvConfig::default()),
            scene_seed: 7,
            episode: 2,
            t: 3,
            done: false,
            scene: SceneFingerprint {
                nq: 30,
                nv: 28,
                na: 0,
                nu: 8,
                nbody: 14,
                ngeom: 40,
                target_rest_z_m: 0.0123,
            },
            obs_rng_before_observe: [1, 2, 3, 4],
            info: StepInfo {
                step: 3,
                termination: Some(Termination::FailedGrasp),
                ..Default::default()
            },
            physics: vec![0.5; 100],
            physics_at_forward: vec![0.25; 100],
            scratch_qpos: vec![0.1; 30],
            cloud: CloudState {
                target_world: vec![[1.0, 2.0, 3.0]; 5],
                obstacle_world: vec![[4.0, 5.0, 6.0]; 2],
                target_seen: 5,
                obstacle_seen: 2,
                frames: 3,
            },
        }
    }

    #[test]
    fn a_blob_decodes_to_the_state_it_encodes() {
        let state = sample();
        assert_eq!(EnvState::decode(&state.encode()).unwrap(), state);
    }

    #[test]
    fn every_truncation_and_every_flipped_bit_is_refused_without_a_panic() {
        let blob = sample().encode();
        for n in 0..blob.len() {
            assert!(EnvState::decode(&blob[..n]).is_err(), "truncated at {n}");
        }
        for i in 0..blob.len() {
            let mut bad = blob.clone();
            bad[i] ^= 0x10;
            assert!(EnvState::decode(&bad).is_err(), "byte {i} flipped");
        }
        let mut longer = blob.clone();
        longer.push(0);
        assert!(matches!(
            EnvState::decode(&longer),
            Err(StateError::Truncated { .. })
        ));
    }

    #[test]
    fn another_format_version_is_refused_by_name() {
        let mut blob = sample().encode();
        blob[8..12].copy_from_slice(&2u32.to_le_bytes());
        let e = EnvState::decode(&blob).unwrap_err();
        assert_eq!(
            e,
            StateError::Version {
                found: 2,
                reads: FORMAT_VERSION
            }
        );
        assert!(e.to_string().contains("version 2"), "{e}");
    }

    #[test]
    fn other_env_options_are_incompatible_but_grouping_is_not() {
        let state = sample();
        assert!(state.check_compatible(&EnvConfig::default()).is_ok());
        let other = EnvConfig {
            num_points: 512,
            ..Default::default()
        };
        assert!(matches!(
            state.check_compatible(&other),
            Err(StateError::Incompatible(_))
        ));
        let grouped = EnvConfig {
            grouping: Some(Default::default()),
            ..Default::default()
        };
        assert!(state.check_compatible(&grouped).is_ok());
    }
}
