/* Potentials of the regulariser (backend/solver/regularizer.py: psi, dpsi).
   Codes as POTENTIAL_CODES; REAL is float or double, #defined by the host. */
#define QUADRATIC 0
#define HUBER 1
#define FAIR 2

inline float dpsi(float t, int kind, float delta) {
    if (kind == HUBER) return clamp(t, -delta, delta);
    if (kind == FAIR) return t / (1.0f + fabs(t) / delta);
    return t;
}

inline REAL psi(REAL t, int kind, REAL delta) {
    REAL a = fabs(t);
    if (kind == HUBER) return a <= delta ? (REAL)0.5 * t * t : delta * a - (REAL)0.5 * delta * delta;
    if (kind == FAIR) {
        REAL u = a / delta;
        if (u < (REAL)1e-2)
            return delta * delta * u * u * ((REAL)0.5 - u * ((REAL)1 / 3 - u * ((REAL)0.25 - u * ((REAL)0.2
                   - u * ((REAL)1 / 6 - u * ((REAL)1 / 7 - u * (REAL)0.125))))));
        return delta * delta * (u - log1p(u));
    }
    return (REAL)0.5 * t * t;
}
