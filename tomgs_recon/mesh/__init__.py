"""tomgs_recon.mesh"""
