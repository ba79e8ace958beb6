"""Render check run at the end of ``scripts/setup.sh``: can ManiSkill build a two-camera env and render?

Run: ``python -m fvla_rl.envs.check``. Exits non-zero with what is wrong and how to fix it.
"""

from __future__ import annotations

import sys


def main() -> int:
    try:
        import sapien
    except Exception as exc:  # noqa: BLE001
        print(f"ERROR: sapien does not import ({exc}). Re-run `bash scripts/setup.sh`.", file=sys.stderr)
        return 1
    try:
        summary = sapien.render.get_device_summary()
    except Exception as exc:  # noqa: BLE001
        print(
            f"ERROR: SAPIEN found no Vulkan device ({exc}).\nInstall a Vulkan driver: on a machine without GPU, "
            "Mesa lavapipe >= 24.3 (`apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1` on "
            "Debian 12; scripts/setup.sh does this).",
            file=sys.stderr,
        )
        return 1
    from fvla_rl.envs.maniskill import make_env

    try:
        env = make_env("PickCube", resolution=64)
        td = env.reset(seed=0)
    except Exception as exc:  # noqa: BLE001
        print(
            f"ERROR: ManiSkill could not build/render PickCube-v1: {type(exc).__name__}: {exc}\n"
            f"SAPIEN devices:\n{summary}\nIf this says 'Failed to find a supported physical device', the Vulkan "
            "driver lacks VK_KHR_external_semaphore_fd: install Mesa >= 24.3 (scripts/setup.sh).",
            file=sys.stderr,
        )
        return 1
    pix = td["pixels"]
    stds = [float(pix[v].float().std()) for v in range(pix.shape[0])]
    env.close()
    if min(stds) < 1.0:
        print(f"ERROR: rendered views are blank (pixel std per view {stds}).", file=sys.stderr)
        return 1
    print(f"render check OK: PickCube-v1, views {tuple(pix.shape)}, pixel std per view {[round(s, 1) for s in stds]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
