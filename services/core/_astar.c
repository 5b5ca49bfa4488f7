/* Compiled seeker A* (eq. 4): a line-for-line port of
 * services.planning.plan_seeker_reference.
 *
 * Identical results are the point, so everything that decides the output is
 * kept as in the Python version:
 *   - the heap is CPython's heapq (same siftdown/siftup), ordered like the
 *     Python tuples (f, counter, node): f compared with == then <, ties by
 *     the unique push counter, so even NaN keys pop in the same order;
 *   - neighbours +x, -x, +y, -y; push only on strict improvement; closed
 *     nodes skipped when popped; early exit when the goal is popped;
 *   - f = (g + c) + lambda1 * manhattan in IEEE double.  Build with
 *     -ffp-contract=off: a fused multiply-add would round differently.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    double f;
    long long counter;
    Py_ssize_t node;
} Entry;

/* Python's (f1, c1, n1) < (f2, c2, n2) for unique counters. */
static inline int entry_lt(const Entry *a, const Entry *b)
{
    if (a->f == b->f)
        return a->counter < b->counter;
    return a->f < b->f;
}

/* heapq._siftdown */
static void siftdown(Entry *heap, Py_ssize_t startpos, Py_ssize_t pos)
{
    Entry newitem = heap[pos];
    while (pos > startpos) {
        Py_ssize_t parentpos = (pos - 1) >> 1;
        if (!entry_lt(&newitem, &heap[parentpos]))
            break;
        heap[pos] = heap[parentpos];
        pos = parentpos;
    }
    heap[pos] = newitem;
}

/* heapq._siftup (CPython's C version: bubble the smaller child to a leaf) */
static void siftup(Entry *heap, Py_ssize_t endpos, Py_ssize_t pos)
{
    Py_ssize_t startpos = pos;
    Py_ssize_t limit = endpos >> 1;
    Entry newitem = heap[pos];
    while (pos < limit) {
        Py_ssize_t childpos = 2 * pos + 1;
        if (childpos + 1 < endpos && !entry_lt(&heap[childpos], &heap[childpos + 1]))
            childpos += 1;
        heap[pos] = heap[childpos];
        pos = childpos;
    }
    heap[pos] = newitem;
    siftdown(heap, startpos, pos);
}

typedef struct {
    Entry *data;
    Py_ssize_t len, cap;
} Heap;

static int heap_push(Heap *h, double f, long long counter, Py_ssize_t node)
{
    if (h->len == h->cap) {
        Py_ssize_t cap = h->cap * 2 + 16;
        Entry *d = (Entry *)realloc(h->data, (size_t)cap * sizeof(Entry));
        if (d == NULL)
            return -1;
        h->data = d;
        h->cap = cap;
    }
    h->data[h->len].f = f;
    h->data[h->len].counter = counter;
    h->data[h->len].node = node;
    h->len += 1;
    siftdown(h->data, 0, h->len - 1);
    return 0;
}

static Entry heap_pop(Heap *h)
{
    Entry last = h->data[--h->len];
    if (h->len > 0) {
        Entry ret = h->data[0];
        h->data[0] = last;
        siftup(h->data, h->len, 0);
        return ret;
    }
    return last;
}

static inline double manhattan(Py_ssize_t x, Py_ssize_t y, Py_ssize_t gx, Py_ssize_t gy)
{
    return (double)((x > gx ? x - gx : gx - x) + (y > gy ? y - gy : gy - y));
}

/* Returns 1 when the goal was reached, 0 when not, -1 on out-of-memory. */
static int search(const double *costs, Py_ssize_t w, Py_ssize_t hgt, Py_ssize_t sx, Py_ssize_t sy,
                  Py_ssize_t gx, Py_ssize_t gy, double lambda1, Py_ssize_t *parent)
{
    Py_ssize_t n = w * hgt;
    Py_ssize_t s = sy * w + sx, t = gy * w + gx;
    double *g = (double *)malloc((size_t)n * sizeof(double));
    unsigned char *closed = (unsigned char *)calloc((size_t)n, 1);
    Heap heap = {NULL, 0, 0};
    long long counter = 0;
    int rc = 0;
    if (g == NULL || closed == NULL)
        goto oom;
    for (Py_ssize_t i = 0; i < n; i++) {
        g[i] = INFINITY;
        parent[i] = -1;
    }
    g[s] = 0.0;
    if (heap_push(&heap, lambda1 * manhattan(sx, sy, gx, gy), 0, s) < 0)
        goto oom;
    while (heap.len > 0) {
        Py_ssize_t u = heap_pop(&heap).node;
        if (closed[u])
            continue;
        if (u == t)
            break;
        closed[u] = 1;
        double gu = g[u];
        Py_ssize_t ux = u % w, uy = u / w;
        Py_ssize_t nb[4][3] = {
            {ux + 1 < w ? u + 1 : -1, ux + 1, uy},
            {ux > 0 ? u - 1 : -1, ux - 1, uy},
            {uy + 1 < hgt ? u + w : -1, ux, uy + 1},
            {uy > 0 ? u - w : -1, ux, uy - 1},
        };
        for (int k = 0; k < 4; k++) {
            Py_ssize_t v = nb[k][0];
            if (v < 0 || closed[v])
                continue;
            double c = costs[v];
            if (c == INFINITY)
                continue;
            double nv = gu + c;
            if (nv < g[v]) {
                Py_ssize_t vx = nb[k][1], vy = nb[k][2];
                g[v] = nv;
                parent[v] = u;
                counter += 1;
                if (heap_push(&heap, nv + lambda1 * manhattan(vx, vy, gx, gy), counter, v) < 0)
                    goto oom;
            }
        }
    }
    rc = g[t] == INFINITY ? 0 : 1;
    goto done;
oom:
    rc = -1;
done:
    free(g);
    free(closed);
    free(heap.data);
    return rc;
}

PyDoc_STRVAR(plan_doc,
"plan(costs, width, height, sx, sy, gx, gy, lambda1) -> list[tuple[int, int]] | None\n\n"
"The seeker A* of services.planning.plan_seeker_reference on a C-contiguous\n"
"float64 buffer of width*height cell-entry costs (row-major [y, x]). The caller\n"
"checks the bounds and the start == goal case.");

static PyObject *plan(PyObject *self, PyObject *args)
{
    Py_buffer buf;
    Py_ssize_t w, hgt, sx, sy, gx, gy;
    double lambda1;
    if (!PyArg_ParseTuple(args, "y*nnnnnnd", &buf, &w, &hgt, &sx, &sy, &gx, &gy, &lambda1))
        return NULL;
    if (w <= 0 || hgt <= 0 || buf.len != (Py_ssize_t)sizeof(double) * w * hgt
        || !(0 <= sx && sx < w && 0 <= sy && sy < hgt && 0 <= gx && gx < w && 0 <= gy && gy < hgt)) {
        PyBuffer_Release(&buf);
        PyErr_SetString(PyExc_ValueError, "costs must hold width*height doubles and start/goal lie inside");
        return NULL;
    }
    Py_ssize_t n = w * hgt;
    Py_ssize_t *parent = (Py_ssize_t *)malloc((size_t)n * sizeof(Py_ssize_t));
    if (parent == NULL) {
        PyBuffer_Release(&buf);
        return PyErr_NoMemory();
    }
    int found;
    Py_BEGIN_ALLOW_THREADS
    found = search((const double *)buf.buf, w, hgt, sx, sy, gx, gy, lambda1, parent);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&buf);
    if (found < 0) {
        free(parent);
        return PyErr_NoMemory();
    }
    if (found == 0) {
        free(parent);
        Py_RETURN_NONE;
    }
    Py_ssize_t len = 0;
    for (Py_ssize_t u = gy * w + gx; u != -1; u = parent[u])
        len++;
    PyObject *path = PyList_New(len);
    if (path == NULL) {
        free(parent);
        return NULL;
    }
    Py_ssize_t i = len;
    for (Py_ssize_t u = gy * w + gx; u != -1; u = parent[u]) {
        PyObject *cell = Py_BuildValue("(nn)", u % w, u / w);
        if (cell == NULL) {
            Py_DECREF(path);
            free(parent);
            return NULL;
        }
        PyList_SET_ITEM(path, --i, cell);
    }
    free(parent);
    return path;
}

static PyMethodDef methods[] = {
    {"plan", plan, METH_VARARGS, plan_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_astar", "Compiled seeker A* (see services.planning.plan_seeker).", -1, methods,
};

PyMODINIT_FUNC PyInit__astar(void)
{
    return PyModule_Create(&module);
}
