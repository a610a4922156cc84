"""``paintlab compress | render``: thin commands over :mod:`carpaint.compress` and :mod:`carpaint.render`.

    paintlab compress FLAKE_BTF.zarr -o MODEL.zarr [--rms X | --relative-rms F | --size-mb N | --components K]
                      [--layout light-rgb] [--group-size 4] [--method gram]
    paintlab render FIT.json -o IMAGE.png [--flakes MODEL.zarr] [--scene sphere] [--env sunny]
                    [--size 128] [--spp 64] [--seed 0] [--processes 2]
                    [--response RESPONSE.json --camera ID] [--exr IMAGE.exr]
"""

from __future__ import annotations

import time

from carpaint import compress, flake_btf, radiometric
from carpaint.render import envmap, material
from carpaint.render.scene import SCENES
from paintlab.cli.common import CommandError, resolution, stage_progress
from store.fit_file import load_fit

USER_ERRORS: tuple[type[Exception], ...] = ()


def cmd_compress(args) -> int:
    if sum(v is not None for v in (args.rms, args.relative_rms, args.size_mb, args.components)) != 1:
        raise CommandError("give exactly one budget: --rms, --relative-rms, --size-mb or --components")
    budget = compress.Budget(rms=args.rms, size_bytes=None if args.size_mb is None else args.size_mb * 1e6,
                             components=args.components, relative_rms=args.relative_rms)
    btf = flake_btf.open_flake_btf(args.btf)
    report = compress.compress(btf, args.output, budget=budget, layout_name=args.layout, method=args.method,
                               group_size=args.group_size, progress=stage_progress("compress"))
    print(f"wrote {args.output}: {report.layout}, groups of {report.group_size}, {int(report.components.sum())} "
          f"components, {report.size_with_mip_bytes / 1e6:.1f} MB with MIP levels, RMS error {report.rms:.4g} 1/sr "
          f"({report.relative_rms:.1%} of the BTF's), {report.seconds['total']:.1f} s")
    return 0


def cmd_render(args) -> int:
    fit = load_fit(args.fit)
    response = None
    if args.response:
        curves = radiometric.load_responses(args.response)
        camera = args.camera or sorted(curves)[0]
        if camera not in curves:
            raise ValueError(f"{args.response}: no curve for camera {camera!r} (has {', '.join(sorted(curves))})")
        response = curves[camera]
    start = time.perf_counter()
    bar = stage_progress("render")
    result = material.render_material(fit, flakes_path=args.flakes, scene=args.scene, environment=args.env,
                                      size=args.size, spp=args.spp, seed=args.seed, processes=args.processes,
                                      response=response, progress=lambda d, n: bar("bands", d, n))
    material.save(result, args.output, exr=args.exr)
    print(f"wrote {args.output}{' and ' + args.exr if args.exr else ''}: {args.scene} under {args.env}, "
          f"{args.size[0]}x{args.size[1]}, {args.spp} spp, "
          f"{'response of ' + response.camera if response else 'filmic tone curve'}, exposure {result.exposure:.3g} "
          f"({time.perf_counter() - start:.1f} s)")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("compress", help="compress a flake BTF store (per-view or view-group PCA, a budget)")
    p.add_argument("btf", help="FLAKE_BTF.zarr (the difference BTF store)")
    p.add_argument("-o", "--output", required=True, help="MODEL.zarr to write")
    p.add_argument("--rms", type=float, help="RMS error budget over the whole BTF, 1/sr")
    p.add_argument("--relative-rms", type=float, help="RMS error budget as a fraction of the BTF's own RMS "
                                                      "(the pipeline's: 0.05)")
    p.add_argument("--size-mb", type=float, help="size budget in MB, MIP levels included")
    p.add_argument("--components", type=int, help="a fixed number of components per view group")
    p.add_argument("--layout", default="light-rgb", choices=list(compress.LAYOUTS))
    p.add_argument("--group-size", type=int, default=4, help="views sharing one spatial basis (1: per view)")
    p.add_argument("--method", default="gram", choices=list(compress.METHODS))
    p.set_defaults(run=cmd_compress)

    p = sub.add_parser("render", help="render a fitted material (sphere or panel under an environment map)")
    p.add_argument("fit", help="FIT.json")
    p.add_argument("-o", "--output", required=True, help="IMAGE.png to write")
    p.add_argument("--flakes", help="MODEL.zarr: the compressed flake BTF (default: f_hom alone)")
    p.add_argument("--scene", default="sphere", choices=list(SCENES))
    p.add_argument("--env", default="sunny", choices=list(envmap.ENVIRONMENTS))
    p.add_argument("--size", type=resolution, default=(128, 128), help="N or WxH pixels")
    p.add_argument("--spp", type=int, default=64, help="samples per pixel")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--processes", type=int, default=1)
    p.add_argument("--response", help="RESPONSE.json (paintlab calibrate-response): tone-map as that camera")
    p.add_argument("--camera", help="the camera of RESPONSE.json (default: the first)")
    p.add_argument("--exr", help="also write the HDR image as EXR")
    p.set_defaults(run=cmd_render)
