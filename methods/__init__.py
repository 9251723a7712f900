"""The method plug-ins. Adding a method: one module here (with its shaders) and one entry below.

Entries are import paths, so listing methods imports no heavy back end: a module imports Mitsuba,
Dr.Jit or moderngl only inside the method that uses it. The framework reaches this registry through
`cloudbench.plugins`; experiments select methods from it by their `kind`.
"""

REGISTRY: dict[str, str] = {
    "reference": "cloudbench.methods.reference:Reference",
    "mitsuba": "cloudbench.methods.mitsuba_volpath:MitsubaVolpath",
    "svs": "cloudbench.methods.svs:SVS",
    "half_angle": "cloudbench.methods.svs:HalfAngle",
    "behrens_ratering": "cloudbench.methods.behrens_ratering:BehrensRatering",
    "raymarch": "cloudbench.methods.raymarch:Raymarch",
}
