"""tomgs_recon.stages"""
