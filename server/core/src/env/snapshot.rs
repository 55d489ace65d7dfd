//! Saving an env's state between two steps and restoring it, into the same env or another of
//! the same options (`env_state` owns the value's blob). A restored env continues bit for bit
//! as the original would for the same actions: MuJoCo's integration state, plus the state its
//! derived quantities (the hand's pose, the camera's, the contacts) were last computed at,
//! since a step reads the hand's pose before its first substep; the IK scratch data's
//! positions; the aggregated cloud; the observation generator; the episode's counters and
//! last info. The observation is drawn again from the restored cloud with the generator as it
//! was before the original drew it, and the frame rendered again, so neither is stored.

use mujoco_rs::prelude::*;

use crate::env_state::{EnvState, SceneFingerprint, StateError};
use crate::error::CoreError;
use crate::rng::Rng;

use super::sim::{STATE_SPEC, Sim};
use super::{Env, ObsSlot};

impl Env {
    /// The env's state now, for `restore_state`; an env never reset has none.
    pub fn save_state(&self) -> Result<EnvState, CoreError> {
        let sim = self
            .sim
            .as_ref()
            .ok_or(CoreError::NoEpisode { env: self.id })?;
        let size = sim.data.model().state_size(STATE_SPEC);
        if size > crate::env_state::MAX_STATE_VALUES {
            return Err(CoreError::State {
                env: self.id,
                source: StateError::Malformed(format!(
                    "this scene's MuJoCo state holds {size} values, more than a saved state may \
                     ({})",
                    crate::env_state::MAX_STATE_VALUES
                )),
            });
        }
        let PhysicsCheckpoint {
            physics,
            physics_at_forward,
            scratch_qpos,
        } = sim.checkpoint();
        Ok(EnvState {
            compat_key: self.compat_key,
            scene_seed: self.scene_seed,
            episode: self.episode,
            t: self.t,
            done: self.done,
            scene: fingerprint(sim),
            obs_rng_before_observe: self.obs_rng_before_observe.state(),
            info: self.info,
            physics,
            physics_at_forward,
            scratch_qpos,
            cloud: self.cloud.state(),
        })
    }

    /// `restore_state_into` the env's own buffers (`points`, `joints`).
    pub fn restore_state(&mut self, state: &EnvState) -> Result<(), CoreError> {
        let mut own = std::mem::take(&mut self.own);
        own.points.resize(4 * self.cfg.num_points, 0.0);
        let done = self.restore_state_into(state, own.slot());
        self.own = own;
        done
    }

    /// Puts the env in `state` (saved by this env or another with the same options), writing
    /// the observation it had into `out`; `info` becomes the saved one. A scene other than the
    /// env's current one is rebuilt from the saved seed first (a reset's cost, once). A state
    /// from other options, or one that does not fit the rebuilt scene, is refused and leaves
    /// the env as it was.
    pub fn restore_state_into(
        &mut self,
        state: &EnvState,
        mut out: ObsSlot<'_>,
    ) -> Result<(), CoreError> {
        let id = self.id;
        let refuse = |source: StateError| CoreError::State { env: id, source };
        state.check_compatible(&self.cfg).map_err(refuse)?;
        if state.t > self.cfg.horizon {
            return Err(refuse(StateError::Malformed(format!(
                "step {} past the horizon {}",
                state.t, self.cfg.horizon
            ))));
        }
        let same_scene = self.sim.is_some() && self.scene_seed == state.scene_seed;
        let mut rebuilt = if same_scene {
            None
        } else {
            match self.build_scene(state.scene_seed) {
                Ok(sim) => Some(sim),
                Err(e) => {
                    self.bind_current_scene()?;
                    return Err(e);
                }
            }
        };
        let fits = {
            let sim = rebuilt
                .as_ref()
                .or(self.sim.as_ref())
                .expect("a scene, current or rebuilt");
            check_fits(sim, state)
        }
        .and_then(|()| {
            let mut probe = crate::cloud::CloudMemory::default();
            probe
                .restore(&self.cloud_cfg, &state.cloud)
                .map_err(StateError::Malformed)
        });
        if let Err(e) = fits {
            if rebuilt.is_some() {
                self.bind_current_scene()?;
            }
            return Err(refuse(e));
        }
        if let Some(sim) = rebuilt.take() {
            self.sim = Some(sim);
        }
        let sim = self.sim.as_mut().expect("a scene");
        sim.rewind(
            &state.physics,
            &state.physics_at_forward,
            &state.scratch_qpos,
        )
        .map_err(refuse)?;
        self.cloud
            .restore(&self.cloud_cfg, &state.cloud)
            .map_err(|e| refuse(StateError::Malformed(e)))?;
        self.scene_seed = state.scene_seed;
        self.episode = state.episode;
        self.t = state.t;
        self.done = state.done;
        self.info = state.info;
        self.obs_rng = Rng::from_state(state.obs_rng_before_observe);
        self.observe_again(&mut out)
    }
}

/// MuJoCo's side of an env's state (what `save_state` keeps of it), for putting the scene
/// back after trying something on it (`Env::probe_grasp`).
pub(super) struct PhysicsCheckpoint {
    physics: Vec<f64>,
    physics_at_forward: Vec<f64>,
    scratch_qpos: Vec<f64>,
}

impl Sim {
    pub(super) fn checkpoint(&self) -> PhysicsCheckpoint {
        let mut physics = vec![0.0; self.data.model().state_size(STATE_SPEC)];
        self.data.read_state_into(STATE_SPEC, &mut physics);
        PhysicsCheckpoint {
            physics,
            physics_at_forward: self.forward_state.clone(),
            scratch_qpos: self.scratch.qpos().to_vec(),
        }
    }

    /// Puts the scene back to `checkpoint`, bit for bit.
    pub(super) fn rewind_to(&mut self, checkpoint: &PhysicsCheckpoint) -> Result<(), StateError> {
        let PhysicsCheckpoint {
            physics,
            physics_at_forward,
            scratch_qpos,
        } = checkpoint;
        self.rewind(physics, physics_at_forward, scratch_qpos)
    }

    /// Sets MuJoCo's state to `physics`, with the derived quantities of the forward pass at
    /// `physics_at_forward` (what a step reads before its first substep), and the IK scratch
    /// data's positions.
    fn rewind(
        &mut self,
        physics: &[f64],
        physics_at_forward: &[f64],
        scratch_qpos: &[f64],
    ) -> Result<(), StateError> {
        let set = |data: &mut MjData<std::sync::Arc<MjModel>>, values: &[f64]| {
            data.set_state(values, STATE_SPEC)
                .map_err(|e| StateError::Malformed(e.to_string()))
        };
        set(&mut self.data, physics_at_forward)?;
        self.data.forward();
        set(&mut self.data, physics)?;
        self.forward_state.clear();
        self.forward_state.extend_from_slice(physics_at_forward);
        self.scratch.qpos_mut().copy_from_slice(scratch_qpos);
        Ok(())
    }
}

impl Env {
    /// Binds the renderer to the env's own scene again (after a rebuild that was not kept).
    fn bind_current_scene(&mut self) -> Result<(), CoreError> {
        match self.sim.as_ref() {
            Some(sim) => self.renderer.bind(sim.data.model()),
            None => Ok(()),
        }
    }
}

/// The counts of a compiled scene that a state must match.
fn fingerprint(sim: &Sim) -> SceneFingerprint {
    let m = sim.data.model().ffi();
    SceneFingerprint {
        nq: m.nq as u32,
        nv: m.nv as u32,
        na: m.na as u32,
        nu: m.nu as u32,
        nbody: m.nbody as u32,
        ngeom: m.ngeom as u32,
        target_rest_z_m: sim.target_rest_z_m,
    }
}

/// Does `state` belong to the scene `sim` (same counts, same settled target, lists of MuJoCo's
/// sizes)?
fn check_fits(sim: &Sim, state: &EnvState) -> Result<(), StateError> {
    let have = fingerprint(sim);
    let want = &state.scene;
    if have.target_rest_z_m.to_bits() != want.target_rest_z_m.to_bits()
        || (have.nq, have.nv, have.na, have.nu, have.nbody, have.ngeom)
            != (want.nq, want.nv, want.na, want.nu, want.nbody, want.ngeom)
    {
        return Err(StateError::Incompatible(format!(
            "scene seed {} rebuilt here is not the scene the state was saved in",
            state.scene_seed
        )));
    }
    let size = sim.data.model().state_size(STATE_SPEC);
    for (name, len, want) in [
        ("physics", state.physics.len(), size),
        ("physics_at_forward", state.physics_at_forward.len(), size),
        ("scratch_qpos", state.scratch_qpos.len(), have.nq as usize),
    ] {
        if len != want {
            return Err(StateError::Malformed(format!(
                "{name} holds {len} values, the scene needs {want}"
            )));
        }
    }
    Ok(())
}
