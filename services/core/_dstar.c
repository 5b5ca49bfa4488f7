/* Compiled incremental seeker planner (eq. 4): D* Lite with a zero heuristic,
 * i.e. Lifelong Planning A* on the reversed grid (Koenig & Likhachev, "D* Lite",
 * AAAI 2002; "Lifelong Planning A*", AIJ 2004), searching from the fixed goal.
 *
 * A line-for-line port of services.core.planning._DStarPy (the pure-Python
 * fallback), which documents the algorithm; the two agree exactly because the
 * result does not depend on the order of expansions:
 *   - g(u) converges to the float64 fixed point d(u) = min_v fl(cost[v] + d(v))
 *     over the 4 neighbours v of u (d(goal) = 0), unique for positive costs;
 *   - the path is read off d canonically: from each cell, the first neighbour
 *     in the order +x, -x, +y, -y with cost[v] + d(v) == d(u) and d(v) < d(u).
 * With a zero heuristic the keys (min(g, rhs)) do not depend on the start, so
 * the seeker moving needs no key modifier; a search stops as soon as no queued
 * key is <= g(start), which leaves every cell an optimal path from the start
 * can touch consistent.  Build with -ffp-contract=off.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    double key;
    int32_t node;
} HEntry;

typedef struct {
    PyObject_HEAD
    Py_ssize_t w, h, n, goal;
    double *cost, *g, *rhs;
    int32_t *pos; /* heap slot of a node, -1 when not queued */
    HEntry *heap;
    Py_ssize_t hlen, hcap;
    long long expanded;
} Planner;

static inline int hlt(const HEntry *a, const HEntry *b)
{
    if (a->key != b->key)
        return a->key < b->key;
    return a->node < b->node;
}

static void h_up(Planner *p, Py_ssize_t i)
{
    HEntry e = p->heap[i];
    while (i > 0) {
        Py_ssize_t par = (i - 1) >> 1;
        if (!hlt(&e, &p->heap[par]))
            break;
        p->heap[i] = p->heap[par];
        p->pos[p->heap[i].node] = (int32_t)i;
        i = par;
    }
    p->heap[i] = e;
    p->pos[e.node] = (int32_t)i;
}

static void h_down(Planner *p, Py_ssize_t i)
{
    HEntry e = p->heap[i];
    for (;;) {
        Py_ssize_t c = 2 * i + 1;
        if (c >= p->hlen)
            break;
        if (c + 1 < p->hlen && hlt(&p->heap[c + 1], &p->heap[c]))
            c += 1;
        if (!hlt(&p->heap[c], &e))
            break;
        p->heap[i] = p->heap[c];
        p->pos[p->heap[i].node] = (int32_t)i;
        i = c;
    }
    p->heap[i] = e;
    p->pos[e.node] = (int32_t)i;
}

static void h_remove(Planner *p, Py_ssize_t u)
{
    Py_ssize_t i = p->pos[u];
    if (i < 0)
        return;
    p->pos[u] = -1;
    p->hlen -= 1;
    if (i == p->hlen)
        return;
    p->heap[i] = p->heap[p->hlen];
    int32_t moved = p->heap[i].node;
    p->pos[moved] = (int32_t)i;
    h_up(p, i);
    if (p->pos[moved] == (int32_t)i)
        h_down(p, i);
}

/* Put u in the queue with key min(g, rhs) when inconsistent, take it out when not. */
static int fix(Planner *p, Py_ssize_t u)
{
    double gu = p->g[u], ru = p->rhs[u];
    Py_ssize_t i = p->pos[u];
    if (gu == ru) {
        h_remove(p, u);
        return 0;
    }
    double key = gu < ru ? gu : ru;
    if (i >= 0) {
        double old = p->heap[i].key;
        p->heap[i].key = key;
        if (key < old)
            h_up(p, i);
        else
            h_down(p, i);
        return 0;
    }
    if (p->hlen == p->hcap) {
        Py_ssize_t cap = p->hcap * 2 + 64;
        HEntry *d = (HEntry *)realloc(p->heap, (size_t)cap * sizeof(HEntry));
        if (d == NULL)
            return -1;
        p->heap = d;
        p->hcap = cap;
    }
    p->heap[p->hlen].key = key;
    p->heap[p->hlen].node = (int32_t)u;
    p->hlen += 1;
    h_up(p, p->hlen - 1);
    return 0;
}

/* The neighbours of u in the order +x, -x, +y, -y; returns how many. */
static inline int neighbours(const Planner *p, Py_ssize_t u, Py_ssize_t out[4])
{
    Py_ssize_t x = u % p->w, y = u / p->w;
    int k = 0;
    if (x + 1 < p->w)
        out[k++] = u + 1;
    if (x > 0)
        out[k++] = u - 1;
    if (y + 1 < p->h)
        out[k++] = u + p->w;
    if (y > 0)
        out[k++] = u - p->w;
    return k;
}

static int update_vertex(Planner *p, Py_ssize_t u)
{
    if (u == p->goal)
        return 0;
    Py_ssize_t nb[4];
    int k = neighbours(p, u, nb);
    double best = INFINITY;
    for (int j = 0; j < k; j++) {
        double c = p->cost[nb[j]] + p->g[nb[j]];
        if (c < best)
            best = c;
    }
    p->rhs[u] = best;
    return fix(p, u);
}

static int compute(Planner *p, Py_ssize_t s)
{
    while (p->hlen > 0 && p->heap[0].key <= p->g[s]) {
        Py_ssize_t u = p->heap[0].node;
        Py_ssize_t nb[4];
        int k = neighbours(p, u, nb);
        p->expanded += 1;
        if (p->g[u] > p->rhs[u]) {
            p->g[u] = p->rhs[u];
            h_remove(p, u);
            double via = p->cost[u] + p->g[u];
            for (int j = 0; j < k; j++) {
                Py_ssize_t v = nb[j];
                if (v != p->goal && via < p->rhs[v]) {
                    p->rhs[v] = via;
                    if (fix(p, v) < 0)
                        return -1;
                }
            }
        } else {
            double via = p->cost[u] + p->g[u];
            p->g[u] = INFINITY;
            if (update_vertex(p, u) < 0)
                return -1;
            for (int j = 0; j < k; j++) {
                Py_ssize_t v = nb[j];
                if (v != p->goal && p->rhs[v] == via && update_vertex(p, v) < 0)
                    return -1;
            }
        }
    }
    return 0;
}

static int set_cost(Planner *p, Py_ssize_t i, double c)
{
    double old = p->cost[i];
    if (old == c)
        return 0;
    p->cost[i] = c;
    Py_ssize_t nb[4];
    int k = neighbours(p, i, nb);
    double gi = p->g[i];
    for (int j = 0; j < k; j++) {
        Py_ssize_t v = nb[j];
        if (v == p->goal)
            continue;
        if (c < old) {
            double via = c + gi;
            if (via < p->rhs[v]) {
                p->rhs[v] = via;
                if (fix(p, v) < 0)
                    return -1;
            }
        } else if (p->rhs[v] == old + gi) {
            if (update_vertex(p, v) < 0)
                return -1;
        }
    }
    return 0;
}

static int valid_cost(double c)
{
    return c > 0.0; /* positive or +inf; rejects NaN, zero and negatives */
}

static void Planner_dealloc(Planner *p)
{
    free(p->cost);
    free(p->g);
    free(p->rhs);
    free(p->pos);
    free(p->heap);
    Py_TYPE(p)->tp_free((PyObject *)p);
}

static int Planner_init(Planner *p, PyObject *args, PyObject *kwds)
{
    Py_buffer buf;
    Py_ssize_t w, h, gx, gy;
    static char *kwlist[] = {"costs", "width", "height", "gx", "gy", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "y*nnnn", kwlist, &buf, &w, &h, &gx, &gy))
        return -1;
    if (w <= 0 || h <= 0 || w * h > INT32_MAX || buf.len != (Py_ssize_t)sizeof(double) * w * h
        || !(0 <= gx && gx < w && 0 <= gy && gy < h)) {
        PyBuffer_Release(&buf);
        PyErr_SetString(PyExc_ValueError, "costs must hold width*height doubles and the goal lie inside");
        return -1;
    }
    Py_ssize_t n = w * h;
    const double *src = (const double *)buf.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (!valid_cost(src[i])) {
            PyBuffer_Release(&buf);
            PyErr_Format(PyExc_ValueError, "cell costs must be > 0 (or inf); index %zd is not", i);
            return -1;
        }
    }
    free(p->cost);
    free(p->g);
    free(p->rhs);
    free(p->pos);
    free(p->heap);
    p->cost = (double *)malloc((size_t)n * sizeof(double));
    p->g = (double *)malloc((size_t)n * sizeof(double));
    p->rhs = (double *)malloc((size_t)n * sizeof(double));
    p->pos = (int32_t *)malloc((size_t)n * sizeof(int32_t));
    p->heap = NULL;
    p->hlen = p->hcap = 0;
    p->expanded = 0;
    if (p->cost == NULL || p->g == NULL || p->rhs == NULL || p->pos == NULL) {
        PyBuffer_Release(&buf);
        PyErr_NoMemory();
        return -1;
    }
    memcpy(p->cost, src, (size_t)n * sizeof(double));
    PyBuffer_Release(&buf);
    for (Py_ssize_t i = 0; i < n; i++) {
        p->g[i] = INFINITY;
        p->rhs[i] = INFINITY;
        p->pos[i] = -1;
    }
    p->w = w;
    p->h = h;
    p->n = n;
    p->goal = gy * w + gx;
    p->rhs[p->goal] = 0.0;
    if (fix(p, p->goal) < 0) {
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

static PyObject *Planner_update(Planner *p, PyObject *args)
{
    Py_buffer ib, vb;
    if (p->cost == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Planner not initialised");
        return NULL;
    }
    if (!PyArg_ParseTuple(args, "y*y*", &ib, &vb))
        return NULL;
    Py_ssize_t m = ib.len / (Py_ssize_t)sizeof(int64_t);
    if (ib.len != m * (Py_ssize_t)sizeof(int64_t) || vb.len != m * (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(&ib);
        PyBuffer_Release(&vb);
        PyErr_SetString(PyExc_ValueError, "update(indices: int64, costs: float64) of equal length");
        return NULL;
    }
    const int64_t *idx = (const int64_t *)ib.buf;
    const double *val = (const double *)vb.buf;
    for (Py_ssize_t j = 0; j < m; j++) {
        if (idx[j] < 0 || idx[j] >= p->n || !valid_cost(val[j])) {
            PyBuffer_Release(&ib);
            PyBuffer_Release(&vb);
            PyErr_Format(PyExc_ValueError, "update %zd: index outside the map or a cost not > 0", j);
            return NULL;
        }
    }
    int rc = 0;
    for (Py_ssize_t j = 0; j < m && rc == 0; j++)
        rc = set_cost(p, (Py_ssize_t)idx[j], val[j]);
    PyBuffer_Release(&ib);
    PyBuffer_Release(&vb);
    if (rc < 0)
        return PyErr_NoMemory();
    Py_RETURN_NONE;
}

static int walk_next(const Planner *p, Py_ssize_t u, Py_ssize_t *next)
{
    Py_ssize_t nb[4];
    int k = neighbours(p, u, nb);
    double gu = p->g[u];
    for (int j = 0; j < k; j++) {
        Py_ssize_t v = nb[j];
        double gv = p->g[v];
        if (gv < gu && p->cost[v] + gv == gu) {
            *next = v;
            return 1;
        }
    }
    return 0;
}

static PyObject *Planner_plan(Planner *p, PyObject *args)
{
    Py_ssize_t sx, sy;
    if (p->cost == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Planner not initialised");
        return NULL;
    }
    if (!PyArg_ParseTuple(args, "nn", &sx, &sy))
        return NULL;
    if (!(0 <= sx && sx < p->w && 0 <= sy && sy < p->h)) {
        PyErr_SetString(PyExc_ValueError, "start outside the map");
        return NULL;
    }
    Py_ssize_t s = sy * p->w + sx;
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = compute(p, s);
    Py_END_ALLOW_THREADS
    if (rc < 0)
        return PyErr_NoMemory();
    if (p->g[s] == INFINITY)
        Py_RETURN_NONE;
    Py_ssize_t len = 1;
    for (Py_ssize_t u = s; u != p->goal; len++) {
        if (!walk_next(p, u, &u) || len > p->n) {
            PyErr_SetString(PyExc_RuntimeError, "no descent from a settled cell (planner invariant broken)");
            return NULL;
        }
    }
    PyObject *path = PyList_New(len);
    if (path == NULL)
        return NULL;
    Py_ssize_t u = s;
    for (Py_ssize_t i = 0; i < len; i++) {
        PyObject *cell = Py_BuildValue("(nn)", u % p->w, u / p->w);
        if (cell == NULL) {
            Py_DECREF(path);
            return NULL;
        }
        PyList_SET_ITEM(path, i, cell);
        if (i + 1 < len)
            walk_next(p, u, &u);
    }
    return path;
}

static PyObject *Planner_distance(Planner *p, PyObject *args)
{
    Py_ssize_t sx, sy;
    if (p->cost == NULL || !PyArg_ParseTuple(args, "nn", &sx, &sy))
        return p->cost == NULL ? (PyErr_SetString(PyExc_RuntimeError, "Planner not initialised"), NULL) : NULL;
    if (!(0 <= sx && sx < p->w && 0 <= sy && sy < p->h)) {
        PyErr_SetString(PyExc_ValueError, "start outside the map");
        return NULL;
    }
    Py_ssize_t s = sy * p->w + sx;
    if (compute(p, s) < 0)
        return PyErr_NoMemory();
    return PyFloat_FromDouble(p->g[s]);
}

static PyObject *Planner_stats(Planner *p, PyObject *Py_UNUSED(ignored))
{
    return Py_BuildValue("{s:L,s:n}", "expanded", p->expanded, "queued", p->hlen);
}

static PyMethodDef Planner_methods[] = {
    {"update", (PyCFunction)Planner_update, METH_VARARGS,
     "update(indices: int64 buffer, costs: float64 buffer): new entry costs of some cells (row-major index)."},
    {"plan", (PyCFunction)Planner_plan, METH_VARARGS,
     "plan(sx, sy) -> list[(x, y)] | None: the canonical optimal path from (sx, sy) to the goal."},
    {"distance", (PyCFunction)Planner_distance, METH_VARARGS, "distance(sx, sy) -> float: eq. (3) cost to the goal."},
    {"stats", (PyCFunction)Planner_stats, METH_NOARGS, "stats() -> {'expanded': ..., 'queued': ...}"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject PlannerType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "services.core._dstar.Planner",
    .tp_doc = "Planner(costs, width, height, gx, gy): incremental seeker planner (see services.core.planning).",
    .tp_basicsize = sizeof(Planner),
    .tp_itemsize = 0,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Planner_init,
    .tp_dealloc = (destructor)Planner_dealloc,
    .tp_methods = Planner_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_dstar", "Compiled incremental seeker planner (see services.core.planning.SeekerPlanner).",
    -1, NULL,
};

PyMODINIT_FUNC PyInit__dstar(void)
{
    if (PyType_Ready(&PlannerType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&PlannerType);
    if (PyModule_AddObject(m, "Planner", (PyObject *)&PlannerType) < 0) {
        Py_DECREF(&PlannerType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
