/*
 * Opt-in compiled control period of the MuJoCo plant (MujocoPlant(kernel="native"),
 * ``[master|slave].options.plant_kernel = "native"`` of the arm stations).
 *
 * One call runs what MujocoPlant.step does per physics step in Python:
 *
 *   mj_step1                                   position/velocity stages
 *   tau_f = b q' + (tau_c + (tau_s - tau_c) e^{-alpha|q'|}) sgn(q')          (3.78)
 *           with sgn(q') = tanh(q'/eps) (eps > 0) or the sign
 *   qfrc  = tau - tau_f
 *   F     = law(t, p - p_0, v)                 the station's force at one site: a Python
 *                                              callable, or given as numbers and evaluated
 *                                              here: the slab (3.81), the operator's grip
 *                                              (a spring-damper to references per step)
 *   qfrc += J(p)^T F                           mj_applyFT at the site's body
 *   qfrc_applied = qfrc; mj_step2              integration (time += timestep)
 *
 * and at the period's end the site's position and velocity (mj_kinematics, mj_comPos,
 * mj_comVel, mj_objectVelocity: what the station reads next, ForceAtTcp.state(fresh=True)).
 *
 * MuJoCo's functions are called through pointers the caller takes from the loaded
 * libmujoco (ctypes), with the model's and data's addresses (``_address``): nothing is
 * linked and no MuJoCo header is needed (mjModel and mjData stay opaque; the arrays
 * used are numpy views of the data's own buffers). tanh and exp are libm's, not numpy's
 * SIMD loops, so results equal the Python path to rounding, not bit for bit
 * (tests/test_native_plant.py).
 */
#define PY_SSIZE_T_CLEAN
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <Python.h>
#include <numpy/arrayobject.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef void (*step_t)(const void *, void *);
typedef void (*objvel_t)(const void *, const void *, int, int, double *, int);
typedef void (*applyft_t)(const void *, void *, const double *, const double *, const double *, int, double *);

static int vec(PyObject *o, npy_intp n, double **out, const char *name) {
    if (!PyArray_Check(o) || PyArray_TYPE((PyArrayObject *)o) != NPY_DOUBLE ||
        !PyArray_IS_C_CONTIGUOUS((PyArrayObject *)o) || PyArray_SIZE((PyArrayObject *)o) < n) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous float64 array of at least %zd entries", name, (Py_ssize_t)n);
        return -1;
    }
    *out = (double *)PyArray_DATA((PyArrayObject *)o);
    return 0;
}

/* A force law given as numbers, evaluated here without a Python call per physics step
 * (the operations and order of the Python law: -ffp-contract=off gives the same bits):
 *
 * - the slab of (3.81), the slave's law: (1, axis, x_e, K_e, D_e). With delta = x[axis] -
 *   x_e, the force on the wall is F_e = K_e delta + D_e delta v[axis] (delta > 0, v[axis] >
 *   0), K_e delta (delta > 0, v[axis] <= 0), else 0; the law returns its reaction on the
 *   robot, -F_e on the axis and -0.0 on the others (ArmSlave.force_on_robot, Wall.force);
 * - the operator's grip, the master's law: (2, K_h, D_h, refs), refs a C-contiguous
 *   (substeps, 6) float64 array of (x_r, x_r') at each physics step's start time: F =
 *   K_h (x_r - x) + D_h (x_r' - v) per axis (ArmMaster.grip; the caller evaluates the
 *   references at the times this loop passes a callable law: t0, then t += ts). */
typedef struct {
    int on, axis; /* on: 0 a callable (or none), 1 the slab, 2 the grip */
    double x_e, ke, de;
    const double *refs;
} NumLaw;

static int parse_law(PyObject *law, NumLaw *w, int substeps) {
    w->on = 0;
    if (!PyTuple_Check(law))
        return 0;
    int kind = PyTuple_Size(law) > 0 ? (int)PyLong_AsLong(PyTuple_GetItem(law, 0)) : -1;
    if (kind == 1 && PyArg_ParseTuple(law, "iiddd", &kind, &w->axis, &w->x_e, &w->ke, &w->de) && w->axis >= 0 &&
        w->axis <= 2) {
        w->on = 1;
        return 0;
    }
    PyObject *refs = NULL;
    double *r;
    if (kind == 2 && PyArg_ParseTuple(law, "iddO", &kind, &w->ke, &w->de, &refs) &&
        vec(refs, 6 * (npy_intp)substeps, &r, "grip references") == 0) {
        w->refs = r;
        w->on = 2;
        return 0;
    }
    PyErr_Clear();
    PyErr_SetString(PyExc_ValueError, "a force law given as numbers must be the slab (1, axis in 0..2, x_e, K_e, D_e) "
                                      "or the grip (2, K_h, D_h, references of shape (substeps, 6))");
    return -1;
}

/* the law's force at physics step i for the site's x, v (task frame) */
static void law_force(const NumLaw *w, int i, const double *x, const double *v, double *f) {
    if (w->on == 2) {
        const double *r = w->refs + 6 * i;
        for (int k = 0; k < 3; k++)
            f[k] = w->ke * (r[k] - x[k]) + w->de * (r[3 + k] - v[k]);
        return;
    }
    double delta = x[w->axis] - w->x_e, fe;
    if (delta <= 0.0)
        fe = 0.0;
    else if (v[w->axis] > 0.0)
        fe = w->ke * delta + w->de * delta * v[w->axis];
    else
        fe = w->ke * delta;
    f[0] = f[1] = f[2] = -0.0;
    f[w->axis] = -fe;
}

/* step(fns, m, d, nv, substeps, t0, ts, tau, qvel, qfrc_applied, site_xpos, friction, law, site) */
static PyObject *plant_step(PyObject *self, PyObject *args) {
    unsigned long long f1, f2, fov, fft, fkin, fcompos, fcomvel, maddr, daddr;
    int nv, substeps, has_friction, objtype, sid, body;
    double t, ts, eps;
    PyObject *tau_o, *qvel_o, *qfrc_o, *xpos_o, *b_o, *c_o, *drop_o, *na_o, *law, *origin_o;
    if (!PyArg_ParseTuple(args, "(KKKKKKK)KKiiddOOOO(iOOOOd)(OOiii)", &f1, &f2, &fov, &fft, &fkin, &fcompos, &fcomvel,
                          &maddr, &daddr, &nv,
                          &substeps, &t, &ts, &tau_o, &qvel_o, &qfrc_o, &xpos_o, &has_friction, &b_o, &c_o, &drop_o,
                          &na_o, &eps, &law, &origin_o, &objtype, &sid, &body))
        return NULL;
    if (nv < 1 || nv > 64) {
        PyErr_SetString(PyExc_ValueError, "nv must be in [1, 64]");
        return NULL;
    }
    double *tau, *qvel, *qfrc_applied, *xpos, *b = NULL, *c = NULL, *drop = NULL, *na = NULL, *origin;
    if (vec(tau_o, nv, &tau, "tau") || vec(qvel_o, nv, &qvel, "qvel") || vec(qfrc_o, nv, &qfrc_applied, "qfrc_applied") ||
        vec(xpos_o, 3 * (npy_intp)(sid + 1), &xpos, "site_xpos") || vec(origin_o, 3, &origin, "origin"))
        return NULL;
    if (has_friction && (vec(b_o, nv, &b, "viscous") || vec(c_o, nv, &c, "coulomb") || vec(drop_o, nv, &drop, "drop") ||
                         vec(na_o, nv, &na, "neg_alpha")))
        return NULL;
    NumLaw num = {0};
    if (law != Py_None && parse_law(law, &num, substeps))
        return NULL;
    step_t step1 = (step_t)(uintptr_t)f1, step2 = (step_t)(uintptr_t)f2;
    step_t kin = (step_t)(uintptr_t)fkin, compos = (step_t)(uintptr_t)fcompos, comvel = (step_t)(uintptr_t)fcomvel;
    objvel_t objvel = (objvel_t)(uintptr_t)fov;
    applyft_t applyft = (applyft_t)(uintptr_t)fft;
    const void *m = (const void *)(uintptr_t)maddr;
    void *d = (void *)(uintptr_t)daddr;

    npy_intp dims[1] = {nv}, three[1] = {3};
    PyObject *tf0 = PyArray_ZEROS(1, dims, NPY_DOUBLE, 0);
    if (tf0 == NULL)
        return NULL;
    PyObject *force = NULL;
    double qfrc[64], v6[6], zero[3] = {0.0, 0.0, 0.0}, fnum[3];
    int have_num = 0;
    for (int i = 0; i < substeps; i++) {
        step1(m, d);
        for (int j = 0; j < nv; j++) {
            double tf = 0.0;
            if (has_friction) {
                double qd = qvel[j];
                double sgn = eps > 0 ? tanh(qd / eps) : (qd > 0 ? 1.0 : (qd < 0 ? -1.0 : qd));
                tf = b[j] * qd + (c[j] + drop[j] * exp(na[j] * fabs(qd))) * sgn;
                if (i == 0)
                    ((double *)PyArray_DATA((PyArrayObject *)tf0))[j] = tf;
                qfrc[j] = tau[j] - tf;
            } else {
                qfrc[j] = tau[j];
            }
        }
        if (law != Py_None && num.on) {
            objvel(m, d, objtype, sid, v6, 0);
            const double *p = xpos + 3 * sid;
            double xs[3], vs[3];
            for (int k = 0; k < 3; k++) {
                xs[k] = p[k] - origin[k];
                vs[k] = v6[3 + k];
            }
            law_force(&num, i, xs, vs, fnum);
            have_num = 1;
            if (fnum[0] != 0.0 || fnum[1] != 0.0 || fnum[2] != 0.0)
                applyft(m, d, fnum, zero, p, body, qfrc);
        } else if (law != Py_None) {
            objvel(m, d, objtype, sid, v6, 0);
            const double *p = xpos + 3 * sid;
            PyObject *x = PyArray_SimpleNew(1, three, NPY_DOUBLE), *v = PyArray_SimpleNew(1, three, NPY_DOUBLE);
            if (x == NULL || v == NULL) {
                Py_XDECREF(x);
                Py_XDECREF(v);
                goto fail;
            }
            double *xd = (double *)PyArray_DATA((PyArrayObject *)x), *vd = (double *)PyArray_DATA((PyArrayObject *)v);
            for (int k = 0; k < 3; k++) {
                xd[k] = p[k] - origin[k];
                vd[k] = v6[3 + k];
            }
            PyObject *tt = PyFloat_FromDouble(t);
            PyObject *r = tt ? PyObject_CallFunctionObjArgs(law, tt, x, v, NULL) : NULL;
            Py_XDECREF(tt);
            Py_DECREF(x);
            Py_DECREF(v);
            if (r == NULL)
                goto fail;
            PyObject *fa = PyArray_FROMANY(r, NPY_DOUBLE, 1, 1, NPY_ARRAY_C_CONTIGUOUS | NPY_ARRAY_ENSURECOPY);
            Py_DECREF(r);
            if (fa == NULL)
                goto fail;
            if (PyArray_SIZE((PyArrayObject *)fa) != 3) {
                Py_DECREF(fa);
                PyErr_SetString(PyExc_ValueError, "the force law must return 3 numbers");
                goto fail;
            }
            Py_XDECREF(force);
            force = fa;
            const double *f = (const double *)PyArray_DATA((PyArrayObject *)fa);
            if (f[0] != 0.0 || f[1] != 0.0 || f[2] != 0.0)
                applyft(m, d, f, zero, p, body, qfrc);
        }
        memcpy(qfrc_applied, qfrc, sizeof(double) * (size_t)nv);
        step2(m, d);
        t += ts; /* mj_step2's Euler advance: d->time += m->opt.timestep */
    }
    if (have_num) { /* the law's force at the last physics step, as the callable's would be */
        force = PyArray_SimpleNew(1, three, NPY_DOUBLE);
        if (force == NULL)
            goto fail;
        memcpy(PyArray_DATA((PyArrayObject *)force), fnum, sizeof fnum);
    }
    if (force == NULL) {
        force = Py_None;
        Py_INCREF(force);
    }
    PyObject *site = Py_None;
    Py_INCREF(site);
    if (law != Py_None) {
        /* the site's state at the period's end, as ForceAtTcp.state(fresh=True) computes it:
           mj_kinematics, mj_comPos, mj_comVel, mj_objectVelocity */
        kin(m, d);
        compos(m, d);
        comvel(m, d);
        objvel(m, d, objtype, sid, v6, 0);
        PyObject *x = PyArray_SimpleNew(1, three, NPY_DOUBLE), *v = PyArray_SimpleNew(1, three, NPY_DOUBLE);
        if (x == NULL || v == NULL) {
            Py_XDECREF(x);
            Py_XDECREF(v);
            Py_DECREF(site);
            goto fail;
        }
        double *xd = (double *)PyArray_DATA((PyArrayObject *)x), *vd = (double *)PyArray_DATA((PyArrayObject *)v);
        const double *p = xpos + 3 * sid;
        for (int k = 0; k < 3; k++) {
            xd[k] = p[k] - origin[k];
            vd[k] = v6[3 + k];
        }
        Py_DECREF(site);
        site = Py_BuildValue("(NN)", x, v);
        if (site == NULL)
            goto fail;
    }
    return Py_BuildValue("(NNN)", tf0, force, site);
fail:
    Py_DECREF(tf0);
    Py_XDECREF(force);
    return NULL;
}

static PyMethodDef methods[] = {
    {"step", plant_step, METH_VARARGS, "One control period of physics steps (see the module docstring)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moddef = {PyModuleDef_HEAD_INIT, "_plant", "Compiled control period of the MuJoCo plant.", -1,
                                    methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__plant(void) {
    import_array();
    return PyModule_Create(&moddef);
}
