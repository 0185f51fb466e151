"""Observables of a dipolophoretic suspension (paper section III), in four modules:

    stress      stresslet_icep, stresslet_h, stresslets (both in one pass), stresslet_sums (their totals
                over unordered pairs), interparticle_stresslet,
                contact_stresslet, isolated_stresslet, particle_stress, particle_pressure, pressure_shares,
                slab_box (pair sums without pairs across walls), wall_contact_forces and wall_contact_stress (sphere-wall forces and their virial)
    structure   pair_distribution (sgn(x) r, z), radial_distribution, angular_distribution,
                shannon_entropy, normalized_entropy_deviation; histogram_accumulator
    dynamics    msd, velocity_autocorrelation, relaxation_time, crossover_time,
                crossover_time_blocks (over a fixed window, with block errors), nearest_neighbor_distance,
                mean_gap;
                correlator_accumulator
    statistics  mean_error (Sokal's integrated autocorrelation time, with a converged flag),
                autocorrelation, combine_replicas, block_analysis, block_average; block_accumulator

Units: lengths in sphere radii a, times in eta / (eps E0^2), velocities in eps a E0^2 / eta,
stresslets in eps E0^2 a^3, stresses and pressures in eps E0^2. Separations R_ab = x_b - x_a.

Every observable is a pure function of JAX arrays. The public functions check shapes (and values,
when those are concrete) and call a jitted core, so they can be used as they are, inside `jax.jit`,
and under `jax.vmap` over frames or ensembles. Pair sums are O(N^2) and run in chunks of target
particles (`lax.scan`), so memory stays O(chunk N), never O(N^2 * 9).

Periodic images: every pair sum uses the minimum image in all three directions and keeps pairs
with |R| < cutoff <= min(box) / 2, so each pair is counted once, over a sphere of images around the
target. With walls this is the same periodic treatment the paper gives long-range hydrodynamics;
sums over `slab_box(box)` instead leave out the pairs across the walls.

Fused pair passes: `stress.stresslet_pair_part` and `structure.histogram_pair_part` are PairParts
(init, body, finish) that `run_pair_parts` runs in one pass over the unordered pairs.

Streaming: `*_accumulator(settings)` returns an Accumulator (init, update, finalize) that closes
over its settings (bins, r_max, kind, shape), so an update and a finalize can never disagree; the
state is a small fixed-size pytree: memory does not grow with the number of frames.
"""
from dipjax.constants import CONTACT
from dipjax.neighbors import minimum_image
from dipjax.observables._common import PAIR_CHUNK_ELEMENTS, PAIR_CHUNK_ELEMENTS_ACCELERATOR, Accumulator, PairPart
from dipjax.observables._common import _pair_chunk as pair_chunk
from dipjax.observables._common import run_pair_parts
from dipjax.observables.dynamics import (CORRELATOR_KINDS, CROSSOVER_FIT, CROSSOVER_FIT_START, CorrelatorState,
                                         CrossoverBlocks, correlator_accumulator, correlator_lag_zero,
                                         crossover_time, crossover_time_blocks, mean_gap, msd,
                                         nearest_neighbor_distance, relaxation_time, velocity_autocorrelation)
from dipjax.observables.statistics import (BLOCK_TAU_FACTOR, LEVELS, MIN_BLOCKS, MIN_REPLICAS_SPREAD, MIN_TAUS,
                                           SOKAL_C, BlockEstimate, BlockState, ReplicaEstimate, SeriesEstimate,
                                           autocorrelation, block_accumulator, block_analysis, block_average,
                                           combine_replicas, mean_error)
from dipjax.observables.stress import (H_PREFACTOR, ICEP_PREFACTOR, ISOLATED_PREFACTOR, Stresslets,
                                       contact_stresslet, interparticle_stresslet, isolated_stresslet,
                                       particle_pressure, particle_stress, pressure_shares, slab_box, slab_tail_sums,
                                       stresslet_h, stresslet_icep, stresslet_sums, stresslets, wall_contact_forces,
                                       wall_contact_stress)
from dipjax.observables.structure import (GEOMETRIES, HISTOGRAM_LEVELS, MAX_HISTOGRAM_BINS, Distribution, Histogram,
                                          angular_distribution, histogram_accumulator, normalized_entropy_deviation,
                                          pair_distribution, radial_distribution, shannon_entropy)
