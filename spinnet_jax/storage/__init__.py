"""What goes to and from disk: point cloud and transform files (io), descriptor files for many
clouds (describe_many, behind `spinnet-describe`) and the verified on-disk descriptor cache that
evaluate.py and spinnet-register share. Callers import the modules
(`from spinnet_jax.storage import io`).
"""
