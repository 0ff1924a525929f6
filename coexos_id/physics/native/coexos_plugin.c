// coexos-id native engine: every explicit force of coexos_id/physics/forces.py (generalized_forces)
// and coexos_id/physics/forcelaws.py as one MuJoCo engine plugin ("coexos.physics").
//
// Capabilities: passive (the forces, in mj_passive) + sensor (stage acc: torque sensors and the
// per-cuff tissue force).  State: the tissue's Maxwell-slip deflections and last axial
// displacements, 2 x (N + 1) mjtNums in d->plugin_state (so mj_getState(mjSTATE_PLUGIN) and
// mujoco.rollout carry them); the new state is computed in compute() and committed in advance()
// (time integration), exactly when the Python reference replaces its TissueState.
//
// Inputs:
//   m->numeric_data, field "coexos_params": every parameter (Params, SimConfig, Condition) in the
//     order of PARAM_FIELDS below (the Python writer reads that order from coexos_param_layout());
//   m->numeric_data, field "coexos_layout": model ids (joints, body, sites, actuators) as numbers;
//   d->ctrl of the 10 actuators named in the layout: q_ref (5), qd_ref (5) of R1-R5.
//
// The linearly implicit friction/lock slope S (Python: StepForces.extra_damping, added to
// dof_damping for the step) is handled without writing the model: the explicit force gets
// qfrc_applied - S*qvel (what the reference's qfrc_applied plus its extra damping force give),
// and h*S is added to the diagonal of this step's inertia d->M after the position stage has
// factorized it, so MuJoCo's Euler integrator factorizes M + h*(dof_damping + S), the same matrix
// as the reference's.  d->M is per-mjData and rebuilt by every position stage: thread-safe with a
// shared const model.  Requirements (checked at init, the first three at every step too; a breach
// is an mju_error, a Python exception): Euler integrator with its implicit damping enabled, some
// dof_damping > 0 (otherwise Euler skips the implicit solve), no constraints (the solver would read
// d->M), and a coexos_layout whose ids are in range.
//
// Supported steppers: mj_step and mujoco.rollout (every stage runs each step).  The drives' PD force
// reads d->ctrl inside the passive stage, which MuJoCo takes to depend on position and velocity
// only: mj_stepSkip/mj_forwardSkip from the velocity stage and mjd_transitionFD's control columns
// would not see a changed ctrl, so use central differences of whole rollouts instead.

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#define NTH 6          // Maxwell-slip elements per cuff (params.HYSTERESIS_THRESHOLDS_M)
#define NSTATE (2 * NTH + 2)
#define NSENSOR 11     // torque sensors R1-R5 (5), tissue force per cuff in the cuff frame (2 x 3)

// ------------------------------------------------------------------ parameter layout (one source)
#define PARAM_FIELDS(X)            \
  X(KP, 5)                         \
  X(KD, 5)                         \
  X(DRIVE_COULOMB, 5)              \
  X(DRIVE_STRIBECK, 5)             \
  X(DRIVE_VISCOUS, 5)              \
  X(DRIVE_ARMATURE, 5)             \
  X(BALANCE_R2, 1)                 \
  X(DRIVE_W_EPS, 1)                \
  X(DRIVE_W_STRIBECK, 1)           \
  X(SLIDER_STIFFNESS, 4)           \
  X(SLIDER_PRELOAD, 4)             \
  X(SLIDER_COULOMB, 4)             \
  X(SLIDER_STRIBECK, 4)            \
  X(SLIDER_V_EPS, 1)               \
  X(SLIDER_V_STRIBECK, 1)          \
  X(STOP_K_LIN, 1)                 \
  X(STOP_K_ROT, 1)                 \
  X(STOP_WIDTH, 1)                 \
  X(LOCK_STIFFNESS, 6)             \
  X(LOCK_DAMPING, 6)               \
  X(LOCK, 6)                       \
  X(GIRDLE_L0, 1)                  \
  X(GIRDLE_STIFFNESS, 1)           \
  X(STRAPPED, 2)                   \
  X(HYST_WEIGHTS, 2 * NTH)         \
  X(HYST_THRESHOLDS, NTH)          \
  X(TISSUE_ELASTIC, 2)             \
  X(TISSUE_VISCOUS, 2)             \
  X(TISSUE_RADIAL_K, 2)            \
  X(TISSUE_RADIAL_D, 2)            \
  X(TISSUE_TORSION, 2)             \
  X(TISSUE_TILT, 2)                \
  X(TISSUE_ROT_D, 2)               \
  X(SLIP_SMOOTHING, 1)             \
  X(SLIP_EPS, 1)

#define LAYOUT_FIELDS(X)           \
  X(ACTIVE_JOINTS, 5)              \
  X(PASSIVE_JOINTS, 6)             \
  X(GH_JOINTS, 3)                  \
  X(HUMERUS_BODY, 1)               \
  X(CUFF_SITES, 4)                 \
  X(QREF_ACTUATORS, 5)             \
  X(QDREF_ACTUATORS, 5)

#define X_SIZE(name, n) P_SIZE_##name = (n),
enum { PARAM_FIELDS(X_SIZE) };
#undef X_SIZE
#define X_OFF(name, n) P_##name, P_END_##name = P_##name + (n) - 1,
enum { PARAM_FIELDS(X_OFF) NPARAM };
#undef X_OFF
#define X_OFF(name, n) L_##name, L_END_##name = L_##name + (n) - 1,
enum { LAYOUT_FIELDS(X_OFF) NLAYOUT };
#undef X_OFF

#define X_NAME(name, n) #name,
#define X_NUM(name, n) (n),
static const char* const kParamNames[] = {PARAM_FIELDS(X_NAME)};
static const int kParamSizes[] = {PARAM_FIELDS(X_NUM)};
static const char* const kLayoutNames[] = {LAYOUT_FIELDS(X_NAME)};
static const int kLayoutSizes[] = {LAYOUT_FIELDS(X_NUM)};
#undef X_NAME
#undef X_NUM

// what the library was built from (coexos_id/physics/native/build.py passes the mujoco version and
// the SHA-256 of this file; the Python loader reads the marker from the file before loading it)
#ifndef COEXOS_BUILD_INFO
#define COEXOS_BUILD_INFO "unknown"
#endif
const char coexos_build_info[] = "coexos-build-info:" COEXOS_BUILD_INFO;

// exported for the Python writer (ctypes): the fields of the numeric blocks in storage order
int coexos_param_count(void) { return (int)(sizeof(kParamSizes) / sizeof(int)); }
const char* coexos_param_name(int i) { return kParamNames[i]; }
int coexos_param_size(int i) { return kParamSizes[i]; }
int coexos_layout_count(void) { return (int)(sizeof(kLayoutSizes) / sizeof(int)); }
const char* coexos_layout_name(int i) { return kLayoutNames[i]; }
int coexos_layout_size(int i) { return kLayoutSizes[i]; }
int coexos_nstate(void) { return NSTATE; }
int coexos_nsensor(void) { return NSENSOR; }

// ------------------------------------------------------------------ per-mjData scratch
typedef struct {
  int nv;
  int param_adr, layout_adr;     // addresses in numeric_data
  mjtNum* qfrc;                  // (nv) explicit force of the step
  mjtNum* damp;                  // (nv) implicit slope S of the step
  mjtNum* jac;                   // (4 sites x (jacp 3 x nv, jacr 3 x nv))
  mjtNum* mdiag_clean;           // (nv) d->M diagonal before our addition
  mjtNum* mdiag_written;         // (nv) d->M diagonal after it
  mjtNum* ld_save;               // (nC) d->qLD while the torque sensor borrows it
  mjtNum* ldinv_save;            // (nv) d->qLDiagInv, likewise
  mjtNum* mdiag_save;            // (nv) d->M diagonal, likewise
  mjtNum* rhs;                   // (nv)
  mjtNum* acc;                   // (nv)
  int written;                   // d->M diagonal holds our addition
  mjtNum new_state[NSTATE];      // tissue state after this step (committed by advance)
  mjtNum qvel_active[5];         // drive velocities of the step
  mjtNum drive_torque[5];        // PD + Coulomb/Stribeck (StepForces.drive_torque_nm)
  mjtNum tissue_local[6];        // StepForces.tissue_force_n
  int computed;                  // compute(passive) ran since the last advance
} CoexosData;

static int find_numeric(const mjModel* m, const char* name, int size) {
  int id = mj_name2id(m, mjOBJ_NUMERIC, name);
  if (id < 0) {
    mju_error("coexos.physics: the model has no <custom><numeric name=\"%s\">: build it with "
              "coexos_id.physics.native.engine.native_model (or models/scene_native.xml)", name);
    return -1;
  }
  if (m->numeric_size[id] != size) {
    mju_error("coexos.physics: numeric field '%s' has size %d, expected %d: rebuild the model with this "
              "version of coexos-id", name, (int)m->numeric_size[id], size);
    return -1;
  }
  return m->numeric_adr[id];
}

// Why the model cannot run this plugin's step, or NULL.  Cheap (O(nv)): checked at init and at every
// step, since the model's options and damping can be changed after the data were made.  The implicit
// friction slope is added to d->M's diagonal and only Euler's damping solve reads it there.
static const char* unsupported_step(const mjModel* m) {
  if (m->opt.integrator != mjINT_EULER) return "the model must use the Euler integrator";
  if (m->opt.disableflags & mjDSBL_EULERDAMP)
    return "Euler's implicit damping must stay enabled (disableflags has eulerdamp)";
  if (m->opt.disableflags & mjDSBL_DAMPER) return "joint damping must stay enabled (disableflags has damper)";
  int any_damping = 0;
  for (int i = 0; i < m->nv; i++) any_damping |= m->dof_damping[i] > 0;
  if (!any_damping) return "some dof_damping must be > 0 (Euler's implicit damping path)";
  return NULL;
}

// Whether the model has anything for the constraint solver (which would read d->M).
static int constrained(const mjModel* m) {
  if (m->opt.disableflags & mjDSBL_CONSTRAINT) return 0;
  int c = m->neq > 0;
  for (int j = 0; j < m->njnt; j++) c |= m->jnt_limited[j];
  for (int t = 0; t < m->ntendon; t++) c |= m->tendon_limited[t];
  for (int i = 0; i < m->nv; i++) c |= m->dof_frictionloss[i] > 0;
  if (!(m->opt.disableflags & mjDSBL_CONTACT)) {
    for (int g = 0; g < m->ngeom; g++) c |= m->geom_contype[g] || m->geom_conaffinity[g];
  }
  return c;
}

// The ids of coexos_layout in range and of the right kind, or the first problem.
static const char* bad_layout(const mjModel* m, const mjtNum* L) {
  for (int i = 0; i < 5 + 6 + 3; i++) {
    int j = (int)L[L_ACTIVE_JOINTS + i];     // active, passive and GH joints are consecutive fields
    if (j < 0 || j >= m->njnt) return "a joint id of coexos_layout is out of range";
    if (m->jnt_type[j] != mjJNT_HINGE && m->jnt_type[j] != mjJNT_SLIDE)
      return "a joint of coexos_layout is not a hinge or a slider";
  }
  int b = (int)L[L_HUMERUS_BODY];
  if (b < 0 || b >= m->nbody) return "the humerus body id of coexos_layout is out of range";
  for (int i = 0; i < 4; i++) {
    int s = (int)L[L_CUFF_SITES + i];
    if (s < 0 || s >= m->nsite) return "a cuff site id of coexos_layout is out of range";
  }
  for (int i = 0; i < 10; i++) {
    int a = (int)L[L_QREF_ACTUATORS + i];     // q_ref and qd_ref actuators are consecutive fields
    if (a < 0 || a >= m->nu) return "an actuator id of coexos_layout is out of range";
  }
  return NULL;
}

static int coexos_nstate_cb(const mjModel* m, int instance) { return NSTATE; }

static int coexos_nsensordata(const mjModel* m, int instance, int sensor_id) { return NSENSOR; }

static size_t scratch_size(const mjModel* m) {
  return (size_t)m->nv * (2 + 24 + 2 + 2 + 2 + 1) + (size_t)m->nC;
}

static void set_pointers(CoexosData* c, mjtNum* buf, const mjModel* m) {
  int nv = m->nv;
  c->qfrc = buf;
  c->damp = c->qfrc + nv;
  c->jac = c->damp + nv;
  c->mdiag_clean = c->jac + 24 * nv;
  c->mdiag_written = c->mdiag_clean + nv;
  c->rhs = c->mdiag_written + nv;
  c->acc = c->rhs + nv;
  c->ldinv_save = c->acc + nv;
  c->mdiag_save = c->ldinv_save + nv;
  c->ld_save = c->mdiag_save + nv;
}

static int coexos_init(const mjModel* m, mjData* d, int instance) {
  const char* why = unsupported_step(m);
  if (why) {
    mju_error("coexos.physics: %s", why);
    return -1;
  }
  if (constrained(m)) {
    mju_error("coexos.physics: the model must have no constraints (the solver would read d->M)");
    return -1;
  }
  int padr = find_numeric(m, "coexos_params", NPARAM);
  int ladr = find_numeric(m, "coexos_layout", NLAYOUT);
  if (padr < 0 || ladr < 0) return -1;
  why = bad_layout(m, m->numeric_data + ladr);
  if (why) {
    mju_error("coexos.physics: %s: rebuild the model with coexos_id.physics.native.engine.native_model", why);
    return -1;
  }
  int nv = m->nv;
  CoexosData* c = (CoexosData*)calloc(1, sizeof(CoexosData));
  if (!c) return -1;
  c->nv = nv;
  c->param_adr = padr;
  c->layout_adr = ladr;
  size_t n = scratch_size(m);
  mjtNum* buf = (mjtNum*)calloc(n, sizeof(mjtNum));
  if (!buf) { free(c); return -1; }
  set_pointers(c, buf, m);
  d->plugin_data[instance] = (uintptr_t)c;
  return 0;
}

static void coexos_destroy(mjData* d, int instance) {
  CoexosData* c = (CoexosData*)d->plugin_data[instance];
  if (c) {
    free(c->qfrc);
    free(c);
  }
  d->plugin_data[instance] = 0;
}

static void coexos_copy(mjData* dest, const mjModel* m, const mjData* src, int instance) {
  const CoexosData* s = (const CoexosData*)src->plugin_data[instance];
  CoexosData* t = (CoexosData*)dest->plugin_data[instance];
  if (!s || !t || s->nv != t->nv) return;
  mjtNum* buf = t->qfrc;
  memcpy(buf, s->qfrc, sizeof(mjtNum) * scratch_size(m));
  *t = *s;
  set_pointers(t, buf, m);
}

static void coexos_reset(const mjModel* m, mjtNum* plugin_state, void* plugin_data, int instance) {
  memset(plugin_state, 0, sizeof(mjtNum) * NSTATE);
  CoexosData* c = (CoexosData*)plugin_data;
  if (c) {
    c->written = 0;
    c->computed = 0;
    memset(c->new_state, 0, sizeof(c->new_state));
  }
}

// ------------------------------------------------------------------ force laws (forcelaws.py)
// The expressions follow the Python ones operation by operation (same association order).

static void smooth_friction(mjtNum v, mjtNum coulomb, mjtNum stribeck, mjtNum v_eps,
                            mjtNum v_stribeck, mjtNum* force, mjtNum* slope) {
  mjtNum r = v / v_stribeck;
  mjtNum decay = exp(-(r * r));
  mjtNum mag = coulomb + stribeck * decay;
  mjtNum th = tanh(v / v_eps);
  mjtNum dmag = stribeck * decay * (-2.0 * v / (v_stribeck * v_stribeck));
  mjtNum s = mag * (1.0 - th * th) / v_eps + dmag * th;
  *force = -(coulomb + stribeck * exp(-(r * r))) * tanh(v / v_eps);
  *slope = s > 0.0 ? s : 0.0;
}

static mjtNum stop_ramp(mjtNum x, mjtNum stiffness, mjtNum width) {
  x = x > 0.0 ? x : 0.0;
  return x < width ? stiffness * (x * x) / (2.0 * width) : stiffness * (x - 0.5 * width);
}

static mjtNum end_stop_force(mjtNum q, mjtNum lo, mjtNum hi, mjtNum stiffness, mjtNum width) {
  return stop_ramp(lo - q, stiffness, width) - stop_ramp(q - hi, stiffness, width);
}

static mjtNum play_gain(mjtNum x, mjtNum thr, mjtNum s) {
  mjtNum t = (x - (thr - s)) / (2.0 * s);
  t = t < 0.0 ? 0.0 : (t > 1.0 ? 1.0 : t);
  return 1.0 - t * t * (3.0 - 2.0 * t);
}

static void play_update(const mjtNum* slip, mjtNum du, const mjtNum* thr, mjtNum smoothing,
                        mjtNum eps, mjtNum* out) {
  mjtNum forward = 0.5 * (1.0 + tanh(0.5 * du / eps));
  for (int i = 0; i < NTH; i++) {
    mjtNum s = smoothing * thr[i];
    out[i] = slip[i] + du * (forward * play_gain(slip[i], thr[i], s) +
                             (1.0 - forward) * play_gain(-slip[i], thr[i], s));
  }
}

// (R^T x) for a row-major 3x3 R whose columns are the frame's axes
static void mul_t(mjtNum out[3], const mjtNum R[9], const mjtNum x[3]) {
  for (int j = 0; j < 3; j++) out[j] = R[j] * x[0] + R[3 + j] * x[1] + R[6 + j] * x[2];
}

static void mul(mjtNum out[3], const mjtNum R[9], const mjtNum x[3]) {
  for (int i = 0; i < 3; i++) out[i] = R[3 * i] * x[0] + R[3 * i + 1] * x[1] + R[3 * i + 2] * x[2];
}

// kinematics.gh_displacement_m(humeral_elevation_rad(R), l0)
static void gh_target(const mjtNum R[9], mjtNum l0_m, mjtNum out[3]) {
  mjtNum cos_phi = R[8];
  mjtNum sin_phi = sqrt(R[2] * R[2] + R[5] * R[5] + 1e-12);
  mjtNum phi = atan2(sin_phi, cos_phi) * (180.0 / M_PI);
  mjtNum l0_mm = l0_m * 1e3;
  mjtNum l_sg = (-1.6e-5 * (phi * phi) + 3e-4 * phi + 1.0) * l0_mm;
  mjtNum ed = phi < 0.0 ? -0.3 * phi : (phi <= 30.0 ? 0.0 : 0.36 * phi - 10.8);
  mjtNum pr = phi < 0.0 ? 0.35 * phi : (phi <= 70.0 ? 0.0 : -0.22 * phi + 15.4);
  ed = ed * (M_PI / 180.0);
  pr = pr * (M_PI / 180.0);
  mjtNum x = l_sg * cos(ed) * cos(pr);
  mjtNum y = l_sg * cos(ed) * sin(pr);
  mjtNum z = l_sg * sin(ed);
  out[0] = x * 1e-3 - l0_m;
  out[1] = y * 1e-3;
  out[2] = z * 1e-3;
}

// ------------------------------------------------------------------ the step's forces

static void compute_forces(const mjModel* m, mjData* d, CoexosData* c, const mjtNum* state) {
  const mjtNum* P = m->numeric_data + c->param_adr;
  const mjtNum* L = m->numeric_data + c->layout_adr;
  int nv = m->nv;
  mjtNum* qfrc = c->qfrc;
  mjtNum* damp = c->damp;
  mju_zero(qfrc, nv);
  mju_zero(damp, nv);
  const mjtNum* qpos = d->qpos;
  const mjtNum* qvel = d->qvel;

  // Drives: trajectory following + Coulomb/Stribeck (viscous is dof_damping) + R2 balance spring.
  for (int i = 0; i < 5; i++) {
    int jnt = (int)L[L_ACTIVE_JOINTS + i];
    int dof = m->jnt_dofadr[jnt];
    mjtNum q = qpos[m->jnt_qposadr[jnt]], w = qvel[dof];
    mjtNum q_ref = d->ctrl[m->actuator_ctrladr[(int)L[L_QREF_ACTUATORS + i]]];
    mjtNum qd_ref = d->ctrl[m->actuator_ctrladr[(int)L[L_QDREF_ACTUATORS + i]]];
    mjtNum pd = P[P_KP + i] * (q_ref - q) + P[P_KD + i] * (qd_ref - w);
    mjtNum fric, slope;
    smooth_friction(w, P[P_DRIVE_COULOMB + i], P[P_DRIVE_STRIBECK + i], P[P_DRIVE_W_EPS],
                    P[P_DRIVE_W_STRIBECK], &fric, &slope);
    mjtNum balance = i == 1 ? P[P_BALANCE_R2] * sin(q) : 0.0;
    mjtNum drive = pd + fric + balance;
    qfrc[dof] += drive + slope * w;
    damp[dof] += slope;
    c->drive_torque[i] = pd + fric;
    c->qvel_active[i] = w;
  }

  // Passive joints: sliders (spring, friction) and cuff rotations; stops and locks on all six.
  for (int i = 0; i < 6; i++) {
    int jnt = (int)L[L_PASSIVE_JOINTS + i];
    int dof = m->jnt_dofadr[jnt];
    mjtNum qp = qpos[m->jnt_qposadr[jnt]], vp = qvel[dof];
    mjtNum is_slider = i < 4 ? 1.0 : 0.0;
    mjtNum k_stop = is_slider * P[P_STOP_K_LIN] + (1 - is_slider) * P[P_STOP_K_ROT];
    mjtNum f = end_stop_force(qp, m->jnt_range[2 * jnt], m->jnt_range[2 * jnt + 1], k_stop,
                              P[P_STOP_WIDTH]) - P[P_LOCK + i] * P[P_LOCK_STIFFNESS + i] * qp;
    mjtNum s_fric = 0.0;
    if (i < 4) {
      mjtNum spring = -(P[P_SLIDER_STIFFNESS + i] * qp + P[P_SLIDER_PRELOAD + i]);
      mjtNum fric;
      smooth_friction(vp, P[P_SLIDER_COULOMB + i], P[P_SLIDER_STRIBECK + i], P[P_SLIDER_V_EPS],
                      P[P_SLIDER_V_STRIBECK], &fric, &s_fric);
      f = f + (spring + fric + s_fric * vp);
    }
    qfrc[dof] += f;
    damp[dof] += P[P_LOCK + i] * P[P_LOCK_DAMPING + i];
    if (i < 4) damp[dof] += s_fric;
  }

  // Shoulder girdle.
  {
    int hb = (int)L[L_HUMERUS_BODY];
    mjtNum target[3];
    gh_target(d->xmat + 9 * hb, P[P_GIRDLE_L0], target);
    for (int k = 0; k < 3; k++) {
      int jnt = (int)L[L_GH_JOINTS + k];
      qfrc[m->jnt_dofadr[jnt]] += -P[P_GIRDLE_STIFFNESS] * (qpos[m->jnt_qposadr[jnt]] - target[k]);
    }
  }

  // Tissue at the cuffs.
  for (int cuff = 0; cuff < 2; cuff++) {
    int se = (int)L[L_CUFF_SITES + 2 * cuff], sa = (int)L[L_CUFF_SITES + 2 * cuff + 1];
    mjtNum* jpe = c->jac + (12 * cuff) * nv;     // 3 x nv each
    mjtNum* jre = jpe + 3 * nv;
    mjtNum* jpa = jre + 3 * nv;
    mjtNum* jra = jpa + 3 * nv;
    mj_jacSite(m, d, jpe, jre, se);
    mj_jacSite(m, d, jpa, jra, sa);
    mjtNum v_rel[3], w_rel[3];
    for (int j = 0; j < 3; j++) {
      mjtNum sv = 0, sw = 0;
      for (int k = 0; k < nv; k++) {
        sv += qvel[k] * (jpa[j * nv + k] - jpe[j * nv + k]);
        sw += qvel[k] * (jra[j * nv + k] - jre[j * nv + k]);
      }
      v_rel[j] = sv;
      w_rel[j] = sw;
    }
    const mjtNum* pe = d->site_xpos + 3 * se;
    const mjtNum* pa = d->site_xpos + 3 * sa;
    const mjtNum* Re = d->site_xmat + 9 * se;
    const mjtNum* Ra = d->site_xmat + 9 * sa;
    mjtNum diff[3] = {pa[0] - pe[0], pa[1] - pe[1], pa[2] - pe[2]};
    mjtNum d_local[3], v_local[3], wl[3];
    mul_t(d_local, Re, diff);
    mul_t(v_local, Re, v_rel);
    mul_t(wl, Re, w_rel);
    mjtNum axial = d_local[2];
    const mjtNum* slip = state + NTH * cuff;
    mjtNum axial_prev = state[2 * NTH + cuff];
    mjtNum* new_slip = c->new_state + NTH * cuff;
    play_update(slip, axial - axial_prev, P + P_HYST_THRESHOLDS, P[P_SLIP_SMOOTHING], P[P_SLIP_EPS],
                new_slip);
    c->new_state[2 * NTH + cuff] = axial;
    const mjtNum* wts = P + P_HYST_WEIGHTS + NTH * cuff;
    mjtNum hyst = 0;
    for (int i = 0; i < NTH; i++) hyst += wts[i] * new_slip[i];
    mjtNum f_axial = hyst + P[P_TISSUE_ELASTIC + cuff] * axial + P[P_TISSUE_VISCOUS + cuff] * v_local[2];
    mjtNum f_local[3];
    for (int j = 0; j < 2; j++) {
      f_local[j] = -(P[P_TISSUE_RADIAL_K + cuff] * d_local[j] + P[P_TISSUE_RADIAL_D + cuff] * v_local[j]);
    }
    f_local[2] = -f_axial;
    // theta = small_rotation_vector(Re^T Ra)
    mjtNum rr[9];
    for (int i = 0; i < 3; i++) {
      for (int j = 0; j < 3; j++) {
        rr[3 * i + j] = Re[i] * Ra[j] + Re[3 + i] * Ra[3 + j] + Re[6 + i] * Ra[6 + j];
      }
    }
    mjtNum theta[3] = {0.5 * (rr[7] - rr[5]), 0.5 * (rr[2] - rr[6]), 0.5 * (rr[3] - rr[1])};
    mjtNum k_rot[3] = {P[P_TISSUE_TILT + cuff], P[P_TISSUE_TILT + cuff], P[P_TISSUE_TORSION + cuff]};
    mjtNum t_local[3];
    for (int j = 0; j < 3; j++) t_local[j] = -(k_rot[j] * theta[j] + P[P_TISSUE_ROT_D + cuff] * wl[j]);
    mjtNum f[3], t[3];
    mul(f, Re, f_local);
    mul(t, Re, t_local);
    mjtNum engaged = P[P_STRAPPED + cuff];
    for (int j = 0; j < 3; j++) {
      f[j] = engaged * f[j];
      t[j] = engaged * t[j];
      c->tissue_local[3 * cuff + j] = engaged * f_local[j];
    }
    for (int k = 0; k < nv; k++) {
      mjtNum a = jpa[k] * f[0] + jpa[nv + k] * f[1] + jpa[2 * nv + k] * f[2];
      mjtNum b = jra[k] * t[0] + jra[nv + k] * t[1] + jra[2 * nv + k] * t[2];
      mjtNum e = jpe[k] * f[0] + jpe[nv + k] * f[1] + jpe[2 * nv + k] * f[2];
      mjtNum r = jre[k] * t[0] + jre[nv + k] * t[1] + jre[2 * nv + k] * t[2];
      qfrc[k] = qfrc[k] + a + b - e - r;
    }
  }
}

static void compute_passive(const mjModel* m, mjData* d, int instance) {
  const char* why = unsupported_step(m);
  if (why) {
    mju_error("coexos.physics: %s", why);
    return;
  }
  CoexosData* c = (CoexosData*)d->plugin_data[instance];
  const mjtNum* state = d->plugin_state + m->plugin_stateadr[instance];
  compute_forces(m, d, c, state);
  int nv = m->nv;
  mjtNum h = m->opt.timestep;
  // explicit part: the reference's qfrc_applied minus the extra damping force MuJoCo would add
  for (int k = 0; k < nv; k++) d->qfrc_passive[k] += c->qfrc[k] - c->damp[k] * d->qvel[k];
  // implicit part: h*S on this step's inertia diagonal (undo a previous addition if the position
  // stage did not run since, e.g. mj_forwardSkip(mjSTAGE_POS))
  for (int k = 0; k < nv; k++) {
    int adr = m->M_rowadr[k] + m->M_rownnz[k] - 1;
    if (c->written && d->M[adr] == c->mdiag_written[k]) d->M[adr] = c->mdiag_clean[k];
    c->mdiag_clean[k] = d->M[adr];
    d->M[adr] += h * c->damp[k];
    c->mdiag_written[k] = d->M[adr];
  }
  c->written = 1;
  c->computed = 1;
}

static void compute_sensor(const mjModel* m, mjData* d, int instance) {
  CoexosData* c = (CoexosData*)d->plugin_data[instance];
  const mjtNum* P = m->numeric_data + c->param_adr;
  const mjtNum* L = m->numeric_data + c->layout_adr;
  int nv = m->nv;
  // acceleration of the Euler step: (M + h*(dof_damping + S)) qacc = qfrc_smooth + qfrc_constraint.
  // d->M already carries h*S; add h*dof_damping, factorize with MuJoCo's own sparse LDL (as Euler
  // does with qH) into d->qLD, solve, then restore d->M's diagonal and d->qLD bit for bit.
  mjtNum h = m->opt.timestep;
  int nC = (int)m->nC;
  memcpy(c->ld_save, d->qLD, sizeof(mjtNum) * nC);
  memcpy(c->ldinv_save, d->qLDiagInv, sizeof(mjtNum) * nv);
  for (int k = 0; k < nv; k++) {
    int adr = m->M_rowadr[k] + m->M_rownnz[k] - 1;
    c->mdiag_save[k] = d->M[adr];
    d->M[adr] += h * m->dof_damping[k];
    c->rhs[k] = d->qfrc_smooth[k] + d->qfrc_constraint[k];
  }
  mj_factorM(m, d);
  mj_solveM(m, d, c->acc, c->rhs, 1);
  for (int k = 0; k < nv; k++) d->M[m->M_rowadr[k] + m->M_rownnz[k] - 1] = c->mdiag_save[k];
  memcpy(d->qLD, c->ld_save, sizeof(mjtNum) * nC);
  memcpy(d->qLDiagInv, c->ldinv_save, sizeof(mjtNum) * nv);
  int sensor_adr = -1;
  for (int s = 0; s < m->nsensor; s++) {
    if (m->sensor_plugin[s] == instance) { sensor_adr = m->sensor_adr[s]; break; }
  }
  if (sensor_adr < 0) return;
  mjtNum* out = d->sensordata + sensor_adr;
  for (int i = 0; i < 5; i++) {
    int dof = m->jnt_dofadr[(int)L[L_ACTIVE_JOINTS + i]];
    mjtNum w = c->qvel_active[i];
    out[i] = c->drive_torque[i] - P[P_DRIVE_VISCOUS + i] * w - P[P_DRIVE_ARMATURE + i] * c->acc[dof];
  }
  for (int j = 0; j < 6; j++) out[5 + j] = c->tissue_local[j];
}

static void coexos_compute(const mjModel* m, mjData* d, int instance, int capability_bit) {
  if (capability_bit & mjPLUGIN_PASSIVE) compute_passive(m, d, instance);
  if (capability_bit & mjPLUGIN_SENSOR) compute_sensor(m, d, instance);
}

static void coexos_advance(const mjModel* m, mjData* d, int instance) {
  CoexosData* c = (CoexosData*)d->plugin_data[instance];
  // the integrator has factorized M + h*(dof_damping + S) by now: give d->M its own diagonal back
  if (c->written) {
    for (int k = 0; k < m->nv; k++) {
      int adr = m->M_rowadr[k] + m->M_rownnz[k] - 1;
      if (d->M[adr] == c->mdiag_written[k]) d->M[adr] = c->mdiag_clean[k];
    }
    c->written = 0;
  }
  if (!c->computed) return;
  mju_copy(d->plugin_state + m->plugin_stateadr[instance], c->new_state, NSTATE);
  c->computed = 0;
}

mjPLUGIN_LIB_INIT(coexos) {
  mjpPlugin plugin;
  mjp_defaultPlugin(&plugin);
  plugin.name = "coexos.physics";
  plugin.capabilityflags = mjPLUGIN_PASSIVE | mjPLUGIN_SENSOR;
  plugin.needstage = mjSTAGE_ACC;
  plugin.nattribute = 0;
  plugin.attributes = NULL;
  plugin.nstate = coexos_nstate_cb;
  plugin.nsensordata = coexos_nsensordata;
  plugin.init = coexos_init;
  plugin.destroy = coexos_destroy;
  plugin.copy = coexos_copy;
  plugin.reset = coexos_reset;
  plugin.compute = coexos_compute;
  plugin.advance = coexos_advance;
  mjp_registerPlugin(&plugin);
}
