/* The single call as a CPython extension function, appended to sf_filter.c when Python's
 * and NumPy's headers are there (safefilter/codegen.py): it reads the three arrays
 * (exact C-contiguous float64 ndarrays), runs sf_one with the GIL released and builds the
 * FilterResult itself, so a call costs one C call instead of ctypes and a dozen Python
 * steps. It takes only the common case (C-contiguous float64 arrays of the compiled
 * shapes) and an answer without error; everything else returns None and the Python
 * side does it the long way (checks, messages, the exact far-field path).
 *
 * The module keeps two references, set once by setup() under the GIL and never changed
 * after: the FilterResult class and the status names. Every call's numbers live on its
 * own stack, so any number of threads may call it at once.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <time.h>

static PyObject* sf_result_type = NULL;
static PyObject* sf_names[3] = {NULL, NULL, NULL};
static PyObject* sf_keys[9] = {NULL};

static double sf_now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* The data of an exact, aligned, C-contiguous float64 ndarray of ndim dimensions, or
 * NULL (anything else takes the long way); its shape in *shape. */
static const double* sf_array(PyObject* obj, int ndim, const npy_intp** shape) {
  if (!PyArray_CheckExact(obj)) return NULL;
  PyArrayObject* arr = (PyArrayObject*)obj;
  if (PyArray_NDIM(arr) != ndim || PyArray_TYPE(arr) != NPY_DOUBLE ||
      !PyArray_ISCARRAY_RO(arr) || PyArray_ISBYTESWAPPED(arr))
    return NULL;
  *shape = PyArray_DIMS(arr);
  return (const double*)PyArray_DATA(arr);
}

static PyObject* sf_py_setup(PyObject* self, PyObject* args) {
  PyObject *cls, *a, *b, *c;
  (void)self;
  if (!PyArg_ParseTuple(args, "OOOO", &cls, &a, &b, &c)) return NULL;
  if (sf_result_type == NULL) {
    const char* keys[9] = {"u",          "status", "slack", "phi",      "active",
                           "solve_time", "rows",   "clf",   "_conflict"};
    for (int i = 0; i < 9; ++i) sf_keys[i] = PyUnicode_InternFromString(keys[i]);
    Py_INCREF(cls); Py_INCREF(a); Py_INCREF(b); Py_INCREF(c);
    sf_names[0] = a; sf_names[1] = b; sf_names[2] = c;
    sf_result_type = cls;
  }
  Py_RETURN_NONE;
}

/* What solve and control share: read (x, obstacles, u_ref) if they take the fast path
 * (exact C-contiguous float64 arrays of the compiled shapes) and run sf_one with the GIL
 * released. Returns its code, or SF_LONG_WAY where the inputs are for the long way; *k:
 * the obstacles passed. */
#define SF_LONG_WAY (-100)
static int sf_fast(PyObject* const* args, npy_intp* k_out, double* u, double* slack,
                   double* phi, unsigned char* active, double* clf, double* conf) {
  const npy_intp *sx = NULL, *so = NULL, *su = NULL;
  int has_o = !(SF_P == 0 && args[1] == Py_None);
  const double* px = sf_array(args[0], 1, &sx);
  const double* po = has_o ? sf_array(args[1], 2, &so) : NULL;
  const double* pu_in = SF_COST ? NULL : sf_array(args[2], 1, &su);
  if (px == NULL || (has_o && po == NULL) || (SF_COST ? args[2] != Py_None : pu_in == NULL))
    return SF_LONG_WAY;
  npy_intp k = has_o ? so[0] : 0;
  if (sx[0] != SF_N || (!SF_COST && su[0] != SF_MU) || k > SF_K ||
      (has_o && so[1] != SF_NO) || (SF_P == 0 && k > 0))
    return SF_LONG_WAY;
  double x[SF_N], o[SF_K * SF_NO + 1], mask[SF_K], uref[SF_MU];
  memcpy(x, px, sizeof x);
  if (k > 0) memcpy(o, po, sizeof(double) * (size_t)(k * SF_NO));
  if (!SF_COST) memcpy(uref, pu_in, sizeof uref);
  for (npy_intp j = 0; j < SF_K; ++j) mask[j] = j < k;
  for (npy_intp j = k * SF_NO; j < SF_K * SF_NO; ++j) o[j] = 0.0;
  int bad, steps, code;
  Py_BEGIN_ALLOW_THREADS
  code = sf_one(x, o, mask, uref, u, slack, phi, active, &bad, &steps, clf, conf);
  Py_END_ALLOW_THREADS
  *k_out = k;
  return code;
}

/* solve(x, obstacles, u_ref, rows): obstacles may be None when the filter has no
 * per-obstacle index (SF_P == 0), u_ref is None for a filter with a cost (SF_COST); rows
 * (the filter's RowLayout) goes into the result. */
static PyObject* sf_py_solve(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  double start = sf_now();
  (void)self;
  if (nargs != 4 || sf_result_type == NULL) Py_RETURN_NONE;
  double u[SF_M], slack, phi[SF_NS], clf[3 * SF_NC + 1], conf[SF_CONF_SIZE];
  unsigned char active[SF_NS];
  npy_intp k = 0;
  int code = sf_fast(args, &k, u, &slack, phi, active, clf, conf);
  if (code < 0) Py_RETURN_NONE; /* an error or the far field: the long way */
  npy_intp dm = SF_MU, dk = SF_P * k + SF_S, dc[2] = {3, SF_NC};
  PyObject *pclf = NULL, *pconf = NULL;
  PyObject* pu = PyArray_SimpleNew(1, &dm, NPY_DOUBLE);
  PyObject* pphi = PyArray_SimpleNew(1, &dk, NPY_DOUBLE);
  PyObject* pact = PyArray_SimpleNew(1, &dk, NPY_BOOL);
  PyObject* res = NULL;
  PyObject* dict = NULL;
  PyObject *pslack = NULL, *ptime = NULL;
  if (pu == NULL || pphi == NULL || pact == NULL) goto done;
  if (conf[0] > 0) { /* infeasible: its conflicting rows, decoded when asked for */
    npy_intp dconf[2] = {(npy_intp)conf[0], SF_CONF_WIDTH};
    PyObject* arr = PyArray_SimpleNew(2, dconf, NPY_DOUBLE);
    if (arr == NULL) goto done;
    memcpy(PyArray_DATA((PyArrayObject*)arr), conf + 1, sizeof(double) * dconf[0] * dconf[1]);
    pconf = Py_BuildValue("(Ni)", arr, SF_K);
    if (pconf == NULL) goto done;
  }
  if (SF_NC > 0) { /* rows V, gamma(V), delta; a column per CLF */
    pclf = PyArray_SimpleNew(2, dc, NPY_DOUBLE);
    if (pclf == NULL) goto done;
    memcpy(PyArray_DATA((PyArrayObject*)pclf), clf, sizeof(double) * 3 * SF_NC);
    PyArray_CLEARFLAGS((PyArrayObject*)pclf, NPY_ARRAY_WRITEABLE);
  }
  memcpy(PyArray_DATA((PyArrayObject*)pu), u, sizeof(double) * SF_MU);
  { /* the rows in use, compacted: each index's first k slots, then the state rows */
    double* dphi = PyArray_DATA((PyArrayObject*)pphi);
    unsigned char* dact = PyArray_DATA((PyArrayObject*)pact);
    for (int p = 0; p < SF_P; ++p) {
      memcpy(dphi + p * k, phi + p * SF_K, sizeof(double) * (size_t)k);
      memcpy(dact + p * k, active + p * SF_K, (size_t)k);
    }
    memcpy(dphi + SF_P * k, phi + SF_PK, sizeof(double) * SF_S);
    memcpy(dact + SF_P * k, active + SF_PK, SF_S);
  }
  PyArray_CLEARFLAGS((PyArrayObject*)pu, NPY_ARRAY_WRITEABLE);
  PyArray_CLEARFLAGS((PyArrayObject*)pphi, NPY_ARRAY_WRITEABLE);
  PyArray_CLEARFLAGS((PyArrayObject*)pact, NPY_ARRAY_WRITEABLE);
  PyTypeObject* type = (PyTypeObject*)sf_result_type;
  res = type->tp_alloc(type, 0);
  if (res == NULL) goto done;
  dict = PyObject_GenericGetDict(res, NULL);
  pslack = PyFloat_FromDouble(slack);
  if (dict == NULL || pslack == NULL) { Py_CLEAR(res); goto done; }
  ptime = PyFloat_FromDouble(sf_now() - start);
  PyObject* vals[9] = {pu, sf_names[code], pslack, pphi, pact, ptime, args[3], pclf, pconf};
  for (int i = 0; i < 9; ++i) {
    if ((i == 7 && SF_NC == 0) || (i == 8 && pconf == NULL)) continue;
    if (vals[i] == NULL || PyDict_SetItem(dict, sf_keys[i], vals[i]) != 0) {
      Py_CLEAR(res);
      break;
    }
  }
done:
  Py_XDECREF(pu); Py_XDECREF(pphi); Py_XDECREF(pact);
  Py_XDECREF(pslack); Py_XDECREF(ptime); Py_XDECREF(dict);
  Py_XDECREF(pclf); Py_XDECREF(pconf);
  return res;
}

/* control(x, obstacles, u_ref) -> (u, status code): the same solve, only u and the code
 * (0 passthrough, 1 projected, 2 infeasible) back, for loops that need no more; None to
 * take the long way, as solve's. */
static PyObject* sf_py_control(PyObject* self, PyObject* const* args, Py_ssize_t nargs) {
  (void)self;
  if (nargs != 3) Py_RETURN_NONE;
  double u[SF_M], slack, phi[SF_NS], clf[3 * SF_NC + 1], conf[SF_CONF_SIZE];
  unsigned char active[SF_NS];
  npy_intp k = 0;
  int code = sf_fast(args, &k, u, &slack, phi, active, clf, conf);
  if (code < 0) Py_RETURN_NONE;
  npy_intp dm = SF_MU;
  PyObject* pu = PyArray_SimpleNew(1, &dm, NPY_DOUBLE);
  if (pu == NULL) return NULL;
  memcpy(PyArray_DATA((PyArrayObject*)pu), u, sizeof(double) * SF_MU);
  PyObject* pcode = PyLong_FromLong(code);
  PyObject* out = pcode == NULL ? NULL : PyTuple_Pack(2, pu, pcode);
  Py_DECREF(pu);
  Py_XDECREF(pcode);
  return out;
}

static PyMethodDef sf_methods[] = {
    {"control", (PyCFunction)(void (*)(void))sf_py_control, METH_FASTCALL,
     "control(x, obstacles, u_ref) -> (u, status code), or None to take the long way"},
    {"setup", sf_py_setup, METH_VARARGS, "setup(FilterResult, *status_names)"},
    {"solve", (PyCFunction)(void (*)(void))sf_py_solve, METH_FASTCALL,
     "solve(x, obstacles, u_ref, rows) -> FilterResult, or None to take the long way"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef sf_module = {PyModuleDef_HEAD_INIT, SF_MODULE_NAME, NULL, -1,
                                       sf_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC SF_PYINIT(void) {
  import_array();
  return PyModule_Create(&sf_module);
}
