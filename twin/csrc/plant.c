/* The compiled path of one robot's plant between two control instants: firmware ticks and
 * MuJoCo steps, with no Python in between.
 *
 * twin/kernel.py builds this file against the installed mujoco wheel's headers and library,
 * and twin/plant.py calls tw_advance once per control period where it would otherwise run
 * `Plant._advance_float`: 2 firmware ticks and 10 physics steps per call in `twin sim`'s
 * hypotrochoid, each of which costs the Python loop 4 to 5 us of interpreter work.
 *
 * Every operation here is the Python path's, in the same order and precision (the plant's in
 * IEEE double, the firmware's in float32 as firmware/core/fw.c computes it; built with
 * -ffp-contract=off, so no fused multiply-add rounds differently): a run on this
 * path equals the Python path's to the last bit, which tests/test_kernel.py holds for every
 * built-in scenario. Where the Python path does something this file does not (a disturbance
 * acting, encoder noise drawn from numpy's generator), Python keeps the tick: the caller
 * does not call tw_advance while one acts or noise is on, and tw_advance itself stops at
 * the tick the next disturbance starts (TW_PYTHON), so that Python carries on from the step
 * and tick it left. Called otherwise, it would step a disturbance's ticks without it.
 *
 * The firmware is a plug-in here too: tw_advance calls the tick through a pointer, with the
 * firmware's own state struct; tw_dspic_tick is the paper's firmware
 * (twin/firmwares/dspic.py's `_tick_float` and `controllers.pid.pid_step`), in float32 as
 * firmware/core/fw.c runs it.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

#include <mujoco/mujoco.h>

/* DsPicFirmware's state for one robot, which lives in this struct on either path (the
 * Python tick reads and writes it through ctypes, twin/kernel.py's DsPicState) */
typedef struct {
  double sp[2], meas[2], duty[2];
  double integ[2], deriv[2], perr[2];
  double rad_per_count_tick;
  double kp, ki, kd, dt, umin, umax, nfilt;
  int64_t counts[2], prev[2];
  int64_t last_cmd_us, watchdog_us, ticks;
  uint8_t armed, tripped, has_prev, has_cmd, sat[2], pad_[2];
} tw_dspic;

typedef void (*tw_tick_fn)(void *fw, int64_t cl, int64_t cr, double now_s, double *duty_l, double *duty_r);

/* the plant's numbers the tick reads, and what it runs on: twin/kernel.py's PlantState. The
 * pointers travel in the struct, so that a call from Python converts two arguments, not six:
 * the call is made once a control period */
typedef struct {
  const mjModel *m;
  mjData *d;
  void *fw;
  tw_tick_fn tick;
  double counts_per_rad, supply_v, vf[2], gear_k[2], period_s, next_start_s;
  int64_t step_count, ticks, steps_per_tick;
  int32_t qpos_l, qpos_r, dof_l, dof_r, act_l, act_r;
  uint8_t open_circuit[2], pad_[6];
} tw_plant;

enum { TW_DONE = 0, TW_DIVERGED = 1, TW_PYTHON = 2 };

/* the layouts by field name, which twin/kernel.py holds its ctypes structures to before the
 * first call: sizes, or offsets by position, would not see two fields of one type swapped */
size_t tw_dspic_size(void) { return sizeof(tw_dspic); }
size_t tw_plant_size(void) { return sizeof(tw_plant); }
typedef struct {
  const char *name; /* NULL ends a table */
  size_t offset;
} tw_field;
#define OFF(T, f) {#f, offsetof(T, f)}
const tw_field tw_dspic_fields[] = {
    OFF(tw_dspic, sp), OFF(tw_dspic, meas), OFF(tw_dspic, duty), OFF(tw_dspic, integ), OFF(tw_dspic, deriv),
    OFF(tw_dspic, perr), OFF(tw_dspic, rad_per_count_tick), OFF(tw_dspic, kp), OFF(tw_dspic, ki),
    OFF(tw_dspic, kd), OFF(tw_dspic, dt), OFF(tw_dspic, umin), OFF(tw_dspic, umax), OFF(tw_dspic, nfilt),
    OFF(tw_dspic, counts), OFF(tw_dspic, prev), OFF(tw_dspic, last_cmd_us), OFF(tw_dspic, watchdog_us),
    OFF(tw_dspic, ticks), OFF(tw_dspic, armed), OFF(tw_dspic, tripped), OFF(tw_dspic, has_prev),
    OFF(tw_dspic, has_cmd), OFF(tw_dspic, sat), OFF(tw_dspic, pad_), {NULL, 0}};
const tw_field tw_plant_fields[] = {
    OFF(tw_plant, m), OFF(tw_plant, d), OFF(tw_plant, fw), OFF(tw_plant, tick), OFF(tw_plant, counts_per_rad),
    OFF(tw_plant, supply_v), OFF(tw_plant, vf), OFF(tw_plant, gear_k), OFF(tw_plant, period_s),
    OFF(tw_plant, next_start_s), OFF(tw_plant, step_count), OFF(tw_plant, ticks), OFF(tw_plant, steps_per_tick),
    OFF(tw_plant, qpos_l), OFF(tw_plant, qpos_r), OFF(tw_plant, dof_l), OFF(tw_plant, dof_r),
    OFF(tw_plant, act_l), OFF(tw_plant, act_r), OFF(tw_plant, open_circuit), OFF(tw_plant, pad_), {NULL, 0}};

/* Python's max(a, b) and min(a, b): the first argument unless the second is strictly beyond */
static float py_max(float a, float b) { return b > a ? b : a; }
static float py_min(float a, float b) { return b < a ? b : a; }

/* controllers.pid.pid_step, one wheel, in float32 as the firmware runs it (firmware/core/fw.c's
 * pid_step): the struct's doubles hold float32 values, cast back exactly */
static float pid(const tw_dspic *f, float error, double *integ, double *deriv, double *perr) {
  float kp = (float)f->kp, ki = (float)f->ki, kd = (float)f->kd, dt = (float)f->dt;
  float umin = (float)f->umin, umax = (float)f->umax, d;
  if (kd > 0.0f) {
    float tf = kd / (py_max(kp, 1e-12f) * (float)f->nfilt);
    d = (tf * (float)*deriv + kd * (error - (float)*perr)) / (tf + dt);
  } else {
    d = 0.0f * error;
  }
  float integral0 = (float)*integ;
  float i_next = integral0 + ki * error * dt;
  float pd = kp * error + d;
  float hi = umax - pd, lo = umin - pd, integral;
  if (error > 0 && i_next > hi)
    integral = py_min(i_next, py_max(integral0, hi));
  else if (error < 0 && i_next < lo)
    integral = py_max(i_next, py_min(integral0, lo));
  else
    integral = i_next;
  float u = kp * error + integral + d;
  u = u < umin ? umin : u > umax ? umax : u;
  *integ = integral;
  *deriv = d;
  *perr = error;
  return u;
}

static void dspic_disarm(tw_dspic *f) {
  f->armed = 0;
  f->duty[0] = f->duty[1] = 0.0;
  f->sat[0] = f->sat[1] = 0;
  for (int i = 0; i < 2; i++) f->integ[i] = f->deriv[i] = f->perr[i] = 0.0;
}

/* DsPicFirmware._tick_float */
void tw_dspic_tick(void *state, int64_t cl, int64_t cr, double now_s, double *duty_l, double *duty_r) {
  tw_dspic *f = (tw_dspic *)state;
  f->ticks += 1;
  f->counts[0] = cl;
  f->counts[1] = cr;
  if (!f->has_prev) {
    f->has_prev = 1;
  } else {
    f->meas[0] = (float)(cl - f->prev[0]) * (float)f->rad_per_count_tick;
    f->meas[1] = (float)(cr - f->prev[1]) * (float)f->rad_per_count_tick;
  }
  f->prev[0] = cl;
  f->prev[1] = cr;
  /* round(now_s * 1e6): nearbyint rounds half to even in the default mode, as Python does */
  if (f->armed && (!f->has_cmd || (int64_t)nearbyint(now_s * 1e6) - f->last_cmd_us > f->watchdog_us)) {
    f->tripped = 1;
    dspic_disarm(f);
  }
  if (!f->armed) {
    *duty_l = *duty_r = 0.0;
    return;
  }
  float ul = pid(f, (float)f->sp[0] - (float)f->meas[0], &f->integ[0], &f->deriv[0], &f->perr[0]);
  float ur = pid(f, (float)f->sp[1] - (float)f->meas[1], &f->integ[1], &f->deriv[1], &f->perr[1]);
  f->duty[0] = ul;
  f->duty[1] = ur;
  f->sat[0] = ul >= f->umax || ul <= f->umin;
  f->sat[1] = ur >= f->umax || ur <= f->umin;
  *duty_l = ul;
  *duty_r = ur;
}

/* Plant._advance_float: n_steps physics steps from p->step_count, a firmware tick at every
 * multiple of steps_per_tick. Returns TW_DONE, TW_DIVERGED (MuJoCo's bad-acceleration
 * warning, after the steps that raised it) or TW_PYTHON (a tick a disturbance acts at: not
 * taken), with p->step_count and p->ticks where it stopped. */
int tw_advance(tw_plant *p, int n_steps) {
  const mjModel *m = p->m;
  mjData *d = p->d;
  void *fw = p->fw;
  tw_tick_fn tick_fn = p->tick;
  int64_t s = p->step_count, end = p->step_count + n_steps, tick = p->ticks, spt = p->steps_per_tick;
  const mjWarningStat *bad = &d->warning[mjWARN_BADQACC];
  int status = TW_DONE;
  while (s < end) {
    if (s == tick * spt) {
      double tt = (double)tick * p->period_s;
      if (tt + 1e-9 >= p->next_start_s) {
        status = TW_PYTHON;
        break;
      }
      double dl, dr;
      tick_fn(fw, (int64_t)floor(d->qpos[p->qpos_l] * p->counts_per_rad),
              (int64_t)floor(d->qpos[p->qpos_r] * p->counts_per_rad), tt, &dl, &dr);
      /* an open circuit: the back-EMF voltage, so the winding carries no current */
      d->ctrl[p->act_l] = p->open_circuit[0] ? p->gear_k[0] * d->qvel[p->dof_l] : dl * p->supply_v * p->vf[0];
      d->ctrl[p->act_r] = p->open_circuit[1] ? p->gear_k[1] * d->qvel[p->dof_r] : dr * p->supply_v * p->vf[1];
      tick += 1;
    }
    int64_t k = (tick * spt < end ? tick * spt : end) - s;
    for (int64_t i = 0; i < k; i++) mj_step(m, d);
    s += k;
    if (bad->number > 0) {
      status = TW_DIVERGED;
      break;
    }
  }
  p->step_count = s;
  p->ticks = tick;
  return status;
}

/* N robots of a mujoco.batch.Batch, one firmware tick each: the encoder counts read from
 * the batch's qpos rows, robot i's firmware (fw[i], the same tick as one robot's), the duty
 * times the supply written to its ctrl row. Plant._advance_array's tick for the robots of a
 * batch where no disturbance acts (all voltage factors 1, no open circuit, no noise): the
 * numpy firmware over 64 robots was a tenth of `twin bench`'s batch. twin/kernel.py's
 * BatchState. */
typedef struct {
  tw_dspic *fw;
  tw_tick_fn tick;
  const double *qpos;
  double *ctrl;
  const double *counts_per_rad; /* per robot: the encoder may differ */
  double supply_v;
  double now_s; /* the tick's time, set before each call: ctypes passes a double only wrapped */
  int64_t n, row; /* robots; the doubles from one robot's state row to the next */
  int32_t qpos_l, qpos_r, act_l, act_r;
} tw_batch;

size_t tw_batch_size(void) { return sizeof(tw_batch); }
const tw_field tw_batch_fields[] = {
    OFF(tw_batch, fw), OFF(tw_batch, tick), OFF(tw_batch, qpos), OFF(tw_batch, ctrl),
    OFF(tw_batch, counts_per_rad), OFF(tw_batch, supply_v), OFF(tw_batch, now_s), OFF(tw_batch, n),
    OFF(tw_batch, row), OFF(tw_batch, qpos_l), OFF(tw_batch, qpos_r), OFF(tw_batch, act_l), OFF(tw_batch, act_r),
    {NULL, 0}};

void tw_batch_tick(tw_batch *b) {
  double tt = b->now_s;
  for (int64_t i = 0; i < b->n; i++) {
    const double *q = b->qpos + i * b->row;
    double *u = b->ctrl + i * b->row, cpr = b->counts_per_rad[i], dl, dr;
    b->tick(&b->fw[i], (int64_t)floor(q[b->qpos_l] * cpr), (int64_t)floor(q[b->qpos_r] * cpr), tt, &dl, &dr);
    /* Python's duty * supply * vf with vf = 1.0: the same product, to the bit */
    u[b->act_l] = dl * b->supply_v * 1.0;
    u[b->act_r] = dr * b->supply_v * 1.0;
  }
}
