//! Strategies for the parts of hcg.v1 requests: pool ids, env ids, tensors, numbers, options,
//! seeds, image kinds and state blobs. Each mixes valid values (the fixture's pool ids, env ids
//! in range, well-formed tensors) with mutated ones (out-of-range and non-finite numbers, wrong
//! dtypes, shapes and lengths, unknown and foreign pools, huge counts, empty fields, random
//! bytes); valid values are the likelier, so that cases get past the first check.

use proptest::prelude::*;
use proptest::sample::{select, subsequence};

use super::super::proto::{self, Dtype, Tensor};
use super::fixture::{PoolRef, Targets};

pub type Boxed<T> = BoxedStrategy<T>;

/// A pool the request names and the id it sends: mostly one of the owner's pools, sometimes
/// the other caller's, sometimes an id no pool has.
pub fn pool_ref(t: &Targets) -> Boxed<(PoolRef, String)> {
    let own: Vec<(PoolRef, String)> = t
        .own
        .iter()
        .enumerate()
        .map(|(i, p)| (PoolRef::Own(i), p.id.clone()))
        .collect();
    let foreign = t.foreign.id.clone();
    let bogus = prop_oneof![
        Just(String::new()),
        Just("pool-00000000000000000000000000000000".to_string()),
        // A real id with one more character, or cut short.
        select(own.clone()).prop_map(|(_, id)| format!("{id}0")),
        select(own.clone()).prop_map(|(_, id)| id[..id.len() - 1].to_string()),
        ".{0,40}",
        "[a-f0-9-]{100,5000}",
    ]
    .prop_map(|id| (PoolRef::Bogus, id));
    prop_oneof![
        8 => select(own),
        1 => Just((PoolRef::Foreign, foreign)),
        1 => bogus,
    ]
    .boxed()
}

/// The request's pool (as `pool_ref`) and a part built for that pool's size (`n` envs; 2 for
/// an id no pool has).
pub fn pooled<R: std::fmt::Debug + Clone + 'static>(
    t: &Targets,
    part: impl Fn(String, u32) -> Boxed<R> + 'static,
) -> Boxed<(Option<PoolRef>, R)> {
    let sizes = t.clone();
    pool_ref(t)
        .prop_flat_map(move |(r, id)| {
            let n = sizes.pool(&r).map_or(2, |p| p.num_envs);
            (Just(Some(r)), part(id, n))
        })
        .boxed()
}

/// Env ids for a pool of `n`: none (all envs), a valid subset in any order, or mutated
/// (repeated, past the pool, huge lists).
pub fn env_ids(n: u32) -> Boxed<Vec<u32>> {
    let all: Vec<u32> = (0..n).collect();
    prop_oneof![
        4 => Just(Vec::new()),
        5 => subsequence(all.clone(), 1..=all.len()).prop_shuffle(),
        1 => (0..n).prop_map(|i| vec![i, i]),
        1 => prop::collection::vec(prop_oneof![Just(n), Just(n + 1), Just(u32::MAX), any::<u32>()], 1..4),
        1 => prop::collection::vec(any::<u32>(), 0..40),
        1 => (1usize..200_000).prop_map(move |len| (0..len as u32).map(|i| i % n.max(1)).collect()),
    ]
    .boxed()
}

/// The number of rows a request for `env_ids` of a pool of `n` steps.
pub fn rows(env_ids: &[u32], n: u32) -> u32 {
    if env_ids.is_empty() {
        n
    } else {
        env_ids.len() as u32
    }
}

/// An f32: mostly a small action component, sometimes any finite value (clipped by the
/// server), sometimes NaN, an infinity, a subnormal or -0.
pub fn f32_value() -> Boxed<f32> {
    prop_oneof![
        8 => -0.05f32..0.05,
        1 => any::<f32>(),
        1 => select(vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MIN_POSITIVE / 2.0, -0.0, f32::MAX]),
    ]
    .boxed()
}

/// An f64 option: mostly in `valid`, sometimes anything, NaN or an infinity.
pub fn f64_value(valid: std::ops::Range<f64>) -> Boxed<Option<f64>> {
    prop_oneof![
        6 => valid.prop_map(Some),
        2 => Just(None),
        1 => any::<f64>().prop_map(Some),
        1 => select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -1.0, 0.0, 1e300]).prop_map(Some),
    ]
    .boxed()
}

/// A u32 option: mostly in `valid`, sometimes unset, sometimes at or past the edges.
pub fn u32_value(valid: std::ops::RangeInclusive<u32>) -> Boxed<Option<u32>> {
    let (lo, hi) = (*valid.start(), *valid.end());
    prop_oneof![
        6 => valid.prop_map(Some),
        3 => Just(None),
        1 => select(vec![0, lo.saturating_sub(1), hi.saturating_add(1), u32::MAX]).prop_map(Some),
        1 => any::<u32>().prop_map(Some),
    ]
    .boxed()
}

/// Any tensor at all: any dtype value (unknown ones too), shapes with zero, huge and
/// overflowing dimensions, random bytes.
pub fn wild_tensor() -> Boxed<Tensor> {
    let dim = prop_oneof![
        Just(0u32),
        Just(1),
        Just(6),
        Just(u32::MAX),
        Just(1 << 16),
        any::<u32>()
    ];
    (
        prop_oneof![0i32..10, any::<i32>()],
        prop::collection::vec(dim, 0..5),
        prop::collection::vec(any::<u8>(), 0..256),
    )
        .prop_map(|(dtype, shape, data)| Tensor {
            dtype,
            shape,
            data: data.into(),
        })
        .boxed()
}

/// A tensor of `dtype` and `shape` whose bytes are `elem` bytes per element, or one byte off.
fn shaped(dtype: Dtype, shape: Vec<u32>, data: Vec<u8>) -> Tensor {
    Tensor {
        dtype: dtype as i32,
        shape,
        data: data.into(),
    }
}

/// A float32 (rows, 6) action tensor, or one that is wrong in one way (or absent).
pub fn actions(rows: u32) -> Boxed<Option<Tensor>> {
    let valid = prop::collection::vec(f32_value(), rows as usize * 6).prop_map(move |v| {
        let data: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        Some(shaped(Dtype::Float32, vec![rows, 6], data))
    });
    let wrong_shape = select(vec![
        vec![rows],
        vec![rows, 7],
        vec![rows + 1, 6],
        vec![6, rows],
        vec![rows, 6, 1],
        vec![],
        vec![u32::MAX, 6],
        vec![u32::MAX, u32::MAX],
    ])
    .prop_map(move |shape| Some(shaped(Dtype::Float32, shape, vec![0; rows as usize * 24])));
    let wrong_dtype = select(vec![
        Dtype::Float64,
        Dtype::Uint8,
        Dtype::Unspecified,
        Dtype::Bool,
    ])
    .prop_map(move |d| Some(shaped(d, vec![rows, 6], vec![0; rows as usize * 24])));
    let wrong_len = prop_oneof![
        Just(0usize),
        Just(1),
        Just(rows as usize * 24 - 1),
        Just(rows as usize * 24 + 4)
    ]
    .prop_map(move |len| Some(shaped(Dtype::Float32, vec![rows, 6], vec![0; len])));
    prop_oneof![
        12 => valid,
        1 => Just(None),
        1 => wrong_shape,
        1 => wrong_dtype,
        1 => wrong_len,
        1 => wild_tensor().prop_map(Some),
    ]
    .boxed()
}

/// An optional bool (rows,) grasp tensor: mostly absent, else 0/1 bytes, bytes past 1, or wrong.
pub fn grasp(rows: u32) -> Boxed<Option<Tensor>> {
    let bools = prop::collection::vec(prop_oneof![9 => 0u8..=1, 1 => any::<u8>()], rows as usize)
        .prop_map(move |v| Some(shaped(Dtype::Bool, vec![rows], v)));
    prop_oneof![
        6 => Just(None),
        3 => bools,
        1 => wild_tensor().prop_map(Some),
    ]
    .boxed()
}

/// Image kinds: mostly known ones, sometimes repeated, unspecified or unknown values.
pub fn image_kinds() -> Boxed<Vec<i32>> {
    prop_oneof![
        3 => Just(Vec::new()),
        4 => subsequence(vec![1, 2, 3, 4], 1..=4).prop_shuffle(),
        1 => prop::collection::vec(prop_oneof![0i32..6, any::<i32>()], 1..6),
        1 => (1i32..5).prop_map(|k| vec![k, k]),
    ]
    .boxed()
}

/// PointNet++ grouping levels: absent, plausible for a small cloud, or with wild numbers.
fn grouping() -> Boxed<Option<proto::GroupingSpec>> {
    let level = (
        prop_oneof![4 => 1u32..64, 1 => any::<u32>()],
        prop_oneof![4 => 0.01f64..0.3, 1 => any::<f64>(), 1 => select(vec![f64::NAN, f64::INFINITY, 0.0, -0.1])],
        prop_oneof![4 => 1u32..32, 1 => select(vec![0, 129, u32::MAX])],
    )
        .prop_map(|(npoint, radius_m, nsample)| proto::GroupingLevel {
            npoint,
            radius_m,
            nsample,
        });
    prop_oneof![
        6 => Just(None),
        2 => prop::collection::vec(level, 0..6).prop_map(|levels| Some(proto::GroupingSpec { levels })),
    ]
    .boxed()
}

/// Pool options: each field unset, small and valid, or mutated; `cheap` keeps the valid values
/// of the costly fields (points, images, horizon) small.
pub fn pool_options() -> Boxed<Option<proto::PoolOptions>> {
    let fields = (
        (
            prop_oneof![5 => 0i32..3, 1 => any::<i32>()],
            prop_oneof![5 => 0i32..4, 1 => any::<i32>()],
        ),
        u32_value(0..=2),
        u32_value(0..=8),
        u32_value(1..=256),
        u32_value(1..=64),
        u32_value(1..=10),
        prop::option::of(any::<bool>()),
        u32_value(16..=48),
        prop::option::of(any::<bool>()),
        prop_oneof![4 => Just(Vec::new()), 1 => image_kinds()],
        u32_value(0..=60),
        grouping(),
    );
    prop_oneof![
        1 => Just(None),
        6 => fields.prop_map(
            |((object_set, split), min_o, max_o, points, target, horizon, auto_reset, image, meshes, images, trigger, grouping)| {
                Some(proto::PoolOptions {
                    object_set,
                    split,
                    min_obstacles: min_o,
                    max_obstacles: max_o,
                    num_points: points,
                    max_target_points: target,
                    horizon,
                    auto_reset,
                    image_size: image,
                    visual_meshes: meshes,
                    images,
                    grasp_trigger_points: trigger,
                    grouping,
                })
            }
        ),
    ]
    .boxed()
}

/// Options that keep a pool small: unset fields would take the server's large defaults (4096
/// points, 224 px, 50 steps), so the costly ones are always set, small.
pub fn small(o: Option<proto::PoolOptions>) -> Option<proto::PoolOptions> {
    let mut o = o.unwrap_or_default();
    o.num_points.get_or_insert(64);
    o.image_size.get_or_insert(24);
    o.horizon.get_or_insert(6);
    o.max_obstacles.get_or_insert(2);
    Some(o)
}

/// Scene seeds for `rows` envs: none, one each, the wrong count, or repeated.
pub fn seeds(rows: u32) -> Boxed<Vec<u64>> {
    prop_oneof![
        4 => Just(Vec::new()),
        4 => prop::collection::vec(any::<u64>(), rows as usize),
        1 => prop::collection::vec(any::<u64>(), 0..8),
        1 => any::<u64>().prop_map(move |s| vec![s; rows as usize]),
    ]
    .boxed()
}

/// State blobs for `rows` envs of pool `id`: its own saved states (valid), another pool's
/// (other options), or damaged ones (cut short, a bit flipped, random, empty, large).
pub fn state_blobs(t: &Targets, id: &str, rows: u32) -> Boxed<Vec<Vec<u8>>> {
    let mine: Vec<Vec<u8>> = t
        .own
        .iter()
        .chain(std::iter::once(&t.foreign))
        .find(|p| p.id == id)
        .map(|p| p.states.clone())
        .unwrap_or_default();
    let every: Vec<Vec<u8>> = t
        .own
        .iter()
        .chain(std::iter::once(&t.foreign))
        .flat_map(|p| p.states.clone())
        .collect();
    let any_state = select(every.clone());
    let damaged = prop_oneof![
        (select(every.clone()), any::<prop::sample::Index>())
            .prop_map(|(b, i)| b[..i.index(b.len())].to_vec()),
        (select(every.clone()), any::<prop::sample::Index>(), 0u8..8).prop_map(|(b, i, bit)| {
            let mut v = b;
            let k = i.index(v.len());
            v[k] ^= 1 << bit;
            v
        }),
        prop::collection::vec(any::<u8>(), 0..512),
        Just(Vec::new()),
        (1usize..4).prop_map(|mb| vec![0xa5; mb << 20]),
    ];
    let n = rows as usize;
    let own = if mine.len() >= n {
        subsequence(mine, n).prop_shuffle().boxed()
    } else {
        prop::collection::vec(any_state.clone(), n).boxed()
    };
    prop_oneof![
        5 => own,
        1 => prop::collection::vec(any_state, n),
        2 => prop::collection::vec(prop_oneof![3 => select(every), 1 => damaged], n),
        1 => prop::collection::vec(select(t.own[0].states.clone()), 0..5),
    ]
    .boxed()
}
